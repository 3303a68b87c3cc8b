# One ctest test per tests/test_*.cpp, run in parallel by ctest. test_main.cpp holds the only doctest main.
#
# The files are built in groups, each group one unity executable (one translation unit): every test file
# parses the same headers (~6 s of the ~7-30 s each takes at -O3, more under the sanitizers) and the pipeline
# tests instantiate the same float models, training loops and exporters, so building ~40 files as ~40
# executables spent most of the CI's build on the same work. Every file is still its own ctest test, running
# only its own cases (doctest --source-file), so ctest runs them in parallel and a failure names the file.
# MARIONETTE_GROUP_TESTS=OFF builds one executable per file instead (faster to rebuild while working on one).
# Files of one group share a translation unit: file-local helpers must not clash (shared ones go in
# testing.hpp, model_testing.hpp or stage1_testing.hpp).
find_package(doctest REQUIRED)
add_library(marionette_test_main OBJECT test_main.cpp)
target_link_libraries(marionette_test_main PUBLIC doctest::doctest marionette_build_flags)

option(MARIONETTE_GROUP_TESTS "build the tests as a few unity executables (OFF: one executable per file)" ON)
# Training runs that check that learning works (about a minute or two in release, labelled `slow`):
# MARIONETTE_SLOW_TESTS=OFF (the sanitizer preset) does not build them; they would take 10x longer there
# and add no memory coverage that the short pipeline tests do not already give.
option(MARIONETTE_SLOW_TESTS "build and run the end-to-end training tests" ON)
set(_slow_tests test_stage1_e2e)

# The groups, sized so that the two cores of a build compile about the same amount (release, at 4900c54:
# pipeline ~100 s, models ~70 s; the op and I/O files 6-35 s each).
set(_group_pipeline test_stage1_pipeline test_stage1_supervised test_stage2 test_retarget test_dynamics_eval)
set(_group_models test_model_stage1 test_sparse_encoder test_vrnn)
set(_group_kernels test_conv3d test_sparse_conv test_gaussian test_parity test_upsample test_norm test_gru)
set(_group_ops test_autograd test_shape_ops test_linalg test_loss test_nn test_optim test_rotation test_storage test_progress)
set(_group_io test_bvh test_checkpoint test_data test_gltf test_io_formats test_kmeans test_medial test_metrics test_npy test_scene test_skeleton test_track
    test_skinning test_synth test_viz)
set(_groups pipeline models kernels ops io)
if(MARIONETTE_SLOW_TESTS)
  list(APPEND _group_pipeline ${_slow_tests})
endif()

# Every test file must be in a group, so that a new one is not silently left out.
file(GLOB _files CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
set(_known test_main ${_slow_tests})
foreach(g ${_groups})
  list(APPEND _known ${_group_${g}})
endforeach()
foreach(f ${_files})
  get_filename_component(name ${f} NAME_WE)
  if(NOT name IN_LIST _known)
    message(FATAL_ERROR "tests/${name}.cpp is in no test group: add it to one of tests/CMakeLists.txt's _group_* lists")
  endif()
endforeach()

# exe from the test files ${ARGN}; unity when there are several.
function(marionette_test_executable exe)
  set(srcs)
  foreach(t ${ARGN})
    list(APPEND srcs ${CMAKE_CURRENT_SOURCE_DIR}/${t}.cpp)
  endforeach()
  add_executable(${exe} ${srcs} $<TARGET_OBJECTS:marionette_test_main>)
  list(LENGTH srcs n)
  if(n GREATER 1)
    set_target_properties(${exe} PROPERTIES UNITY_BUILD ON UNITY_BUILD_BATCH_SIZE 0)
  endif()
  target_link_libraries(${exe} PRIVATE doctest::doctest marionette_build_flags)
  if(test_scene IN_LIST ARGN)  # the character-file reader, when the build has assimp (top-level CMakeLists.txt)
    target_link_libraries(${exe} PRIVATE marionette_assimp)
  endif()
  target_compile_definitions(${exe} PRIVATE MARIONETTE_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}")
endfunction()

foreach(g ${_groups})
  if(MARIONETTE_GROUP_TESTS)
    marionette_test_executable(test_${g} ${_group_${g}})
  endif()
  foreach(t ${_group_${g}})
    if(MARIONETTE_GROUP_TESTS)
      add_test(NAME ${t} COMMAND test_${g} --source-file=*/${t}.cpp)
    else()
      marionette_test_executable(${t} ${t})
      add_test(NAME ${t} COMMAND ${t})
    endif()
    if(t IN_LIST _slow_tests)
      set_tests_properties(${t} PROPERTIES LABELS "unit;slow" ENVIRONMENT "OMP_NUM_THREADS=1")
    else()
      set_tests_properties(${t} PROPERTIES LABELS unit ENVIRONMENT "OMP_NUM_THREADS=2")
    endif()
  endforeach()
endforeach()
