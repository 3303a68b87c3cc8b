cmake_minimum_required(VERSION 3.21)
project(marionette VERSION 0.1.0 LANGUAGES CXX
        DESCRIPTION "A from-scratch CPU neural engine and Neural Marionette (Bae et al., AAAI 2022)")

# ---- options ------------------------------------------------------------------------------------
set(_top ${PROJECT_IS_TOP_LEVEL})
option(MARIONETTE_BUILD_TESTS "Build the doctest suite" ${_top})
option(MARIONETTE_BUILD_EXAMPLES "Build the examples (run as smoke tests)" ${_top})
option(MARIONETTE_BUILD_BENCH "Build the microbenchmarks" ${_top})
option(MARIONETTE_BUILD_TOOLS "Build the marionette command-line tool" ${_top})
option(MARIONETTE_OPENMP "Use OpenMP behind marionette::parallel_for" ON)
option(MARIONETTE_ASSIMP "Read rigged, animated characters through assimp (libassimp-dev) in the tool and tests, if found" ON)
set(MARIONETTE_SIMD "native" CACHE STRING "SIMD for marionette's own targets: native, avx512, avx2, none")
set_property(CACHE MARIONETTE_SIMD PROPERTY STRINGS native avx512 avx2 none)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

include(GNUInstallDirs)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(nanoflann REQUIRED)
find_package(cereal REQUIRED)
if(MARIONETTE_OPENMP)
  find_package(OpenMP REQUIRED)
endif()
# assimp is optional and never a dependency of the library target: only io/assimp_scene.hpp includes it,
# and only `marionette import` and its test use that header (marionette_assimp below).
if(MARIONETTE_ASSIMP)
  find_package(assimp CONFIG QUIET)
endif()

# ---- the library: an INTERFACE target ------------------------------------------------------------
add_library(marionette INTERFACE)
add_library(marionette::marionette ALIAS marionette)
target_compile_features(marionette INTERFACE cxx_std_17)
target_include_directories(marionette INTERFACE
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_link_libraries(marionette INTERFACE Eigen3::Eigen nanoflann::nanoflann cereal::cereal)
if(MARIONETTE_OPENMP)
  target_link_libraries(marionette INTERFACE OpenMP::OpenMP_CXX)
endif()

# Build flags for marionette's own executables (not exported: an installed consumer picks its own
# -march; the headers select the SIMD path from the compiler's target macros).
add_library(marionette_build_flags INTERFACE)
if(MARIONETTE_SIMD STREQUAL "native")
  target_compile_options(marionette_build_flags INTERFACE -march=native)
elseif(MARIONETTE_SIMD STREQUAL "avx512")
  target_compile_options(marionette_build_flags INTERFACE -mavx512f -mavx512bw -mavx512vl -mavx512dq -mavx2 -mfma)
elseif(MARIONETTE_SIMD STREQUAL "avx2")
  target_compile_options(marionette_build_flags INTERFACE -mavx2 -mfma)
  target_compile_definitions(marionette_build_flags INTERFACE MARIONETTE_SIMD_AVX2)
elseif(MARIONETTE_SIMD STREQUAL "none")
  target_compile_definitions(marionette_build_flags INTERFACE MARIONETTE_SIMD_NONE)
else()
  message(FATAL_ERROR "MARIONETTE_SIMD must be native, avx512, avx2 or none (got '${MARIONETTE_SIMD}')")
endif()
target_compile_options(marionette_build_flags INTERFACE -Wall -Wextra)
# GCC 12 reports false -Wmaybe-uninitialized from its own AVX-512 headers (the _mm512_undefined_* idiom inlined
# into our hsum); they made the CI log megabytes long and hid real warnings.
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  target_compile_options(marionette_build_flags INTERFACE -Wno-maybe-uninitialized)
endif()
target_link_libraries(marionette_build_flags INTERFACE marionette::marionette)
# For the executables that read character files: assimp and MARIONETTE_HAVE_ASSIMP=1 when found, nothing else.
add_library(marionette_assimp INTERFACE)
if(MARIONETTE_ASSIMP AND assimp_FOUND)
  target_link_libraries(marionette_assimp INTERFACE assimp::assimp)
  target_compile_definitions(marionette_assimp INTERFACE MARIONETTE_HAVE_ASSIMP=1)
  message(STATUS "marionette: assimp ${assimp_VERSION} found: `marionette import` reads character files")
else()
  message(STATUS "marionette: assimp not found (Debian: libassimp-dev): `marionette import` is left out")
endif()

# ---- subprojects ---------------------------------------------------------------------------------
if(MARIONETTE_BUILD_TESTS OR MARIONETTE_BUILD_EXAMPLES)
  enable_testing()
endif()
if(MARIONETTE_BUILD_TESTS)
  add_subdirectory(tests)
endif()
if(MARIONETTE_BUILD_EXAMPLES)
  add_subdirectory(examples)
endif()
if(MARIONETTE_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(MARIONETTE_BUILD_TOOLS AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/tools/CMakeLists.txt)
  add_subdirectory(tools)
endif()

# ---- install: headers, CMake package config, pkg-config ------------------------------------------
include(CMakePackageConfigHelpers)
install(DIRECTORY include/marionette DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(TARGETS marionette EXPORT marionetteTargets)
install(EXPORT marionetteTargets NAMESPACE marionette:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/marionette)
configure_package_config_file(cmake/marionetteConfig.cmake.in
  ${CMAKE_CURRENT_BINARY_DIR}/marionetteConfig.cmake
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/marionette)
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/marionetteConfigVersion.cmake
  COMPATIBILITY SameMinorVersion ARCH_INDEPENDENT)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/marionetteConfig.cmake
              ${CMAKE_CURRENT_BINARY_DIR}/marionetteConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/marionette)
set(MARIONETTE_PC_OPENMP "")
if(MARIONETTE_OPENMP)
  set(MARIONETTE_PC_OPENMP "-fopenmp")
endif()
configure_file(cmake/marionette.pc.in ${CMAKE_CURRENT_BINARY_DIR}/marionette.pc @ONLY)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/marionette.pc DESTINATION ${CMAKE_INSTALL_DATADIR}/pkgconfig)
