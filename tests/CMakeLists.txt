# One ctest test per tests/test_*.cpp, run in parallel by ctest. Most files are their own executable, so that
# a change to one op rebuilds one test; the pipeline and model tests are built in two groups (below).
# test_main.cpp holds the only doctest main.
find_package(doctest REQUIRED)
add_library(marionette_test_main OBJECT test_main.cpp)
target_link_libraries(marionette_test_main PUBLIC doctest::doctest marionette_build_flags)
file(GLOB _tests CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
list(REMOVE_ITEM _tests ${CMAKE_CURRENT_SOURCE_DIR}/test_main.cpp)
# Training runs that check that learning works (about a minute each in release, labelled `slow`):
# MARIONETTE_SLOW_TESTS=OFF (the sanitizer preset) does not build them; they would take 10x longer there
# and add no memory coverage that the short pipeline tests do not already give.
option(MARIONETTE_SLOW_TESTS "build and run the end-to-end training tests" ON)
set(_slow_tests test_stage1_e2e)
if(NOT MARIONETTE_SLOW_TESTS)
  foreach(t ${_slow_tests})
    list(REMOVE_ITEM _tests ${CMAKE_CURRENT_SOURCE_DIR}/${t}.cpp)
  endforeach()
endif()
# Groups: the tests of the two stages' pipelines (and the end-to-end training test) each instantiate the same
# float models, training loops, kernels and exporters, 1-3 minutes of -O3 apiece and most of it the same code
# (the CI build compiled them for ~12 minutes of CPU). Each group is one unity executable (one translation
# unit): test_pipeline, and test_models for the detector, sparse encoder and VRNN tests. Every file is still
# its own ctest test, running only its own cases (doctest --source-file), so ctest runs them in parallel.
function(marionette_test_group exe)
  set(srcs)
  foreach(t ${ARGN})
    list(APPEND srcs ${CMAKE_CURRENT_SOURCE_DIR}/${t}.cpp)
  endforeach()
  add_executable(${exe} ${srcs} $<TARGET_OBJECTS:marionette_test_main>)
  set_target_properties(${exe} PROPERTIES UNITY_BUILD ON UNITY_BUILD_BATCH_SIZE 0)
  target_link_libraries(${exe} PRIVATE doctest::doctest marionette_build_flags)
  target_compile_definitions(${exe} PRIVATE MARIONETTE_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}")
  foreach(t ${ARGN})
    add_test(NAME ${t} COMMAND ${exe} --source-file=*/${t}.cpp)
    set_tests_properties(${t} PROPERTIES LABELS unit ENVIRONMENT "OMP_NUM_THREADS=2")
  endforeach()
endfunction()
set(_pipeline_tests test_stage1_pipeline test_stage1_supervised test_stage2 test_retarget test_dynamics_eval)
if(MARIONETTE_SLOW_TESTS)
  list(APPEND _pipeline_tests ${_slow_tests})
endif()
set(_model_tests test_model_stage1 test_sparse_encoder test_vrnn)
foreach(t ${_pipeline_tests} ${_model_tests})
  list(REMOVE_ITEM _tests ${CMAKE_CURRENT_SOURCE_DIR}/${t}.cpp)
endforeach()
marionette_test_group(test_pipeline ${_pipeline_tests})
marionette_test_group(test_models ${_model_tests})
foreach(src ${_tests})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src} $<TARGET_OBJECTS:marionette_test_main>)
  target_link_libraries(${name} PRIVATE doctest::doctest marionette_build_flags)
  target_compile_definitions(${name} PRIVATE MARIONETTE_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}")
  add_test(NAME ${name} COMMAND ${name})
  set_tests_properties(${name} PROPERTIES LABELS unit ENVIRONMENT "OMP_NUM_THREADS=2")
endforeach()
if(MARIONETTE_SLOW_TESTS)
  foreach(t ${_slow_tests})
    set_tests_properties(${t} PROPERTIES LABELS "unit;slow" ENVIRONMENT "OMP_NUM_THREADS=1")
  endforeach()
endif()

