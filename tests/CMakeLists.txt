# One executable per tests/test_*.cpp, each registered with ctest, so that a change to one op rebuilds
# one test and ctest runs them in parallel. test_main.cpp holds the only doctest main.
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
foreach(src ${_tests})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src} $<TARGET_OBJECTS:marionette_test_main>)
  target_link_libraries(${name} PRIVATE doctest::doctest marionette_build_flags)
  target_compile_definitions(${name} PRIVATE MARIONETTE_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}")
  add_test(NAME ${name} COMMAND ${name})
  set_tests_properties(${name} PROPERTIES LABELS unit ENVIRONMENT "OMP_NUM_THREADS=2")
endforeach()
foreach(t ${_slow_tests})
  if(TARGET ${t})
    set_tests_properties(${t} PROPERTIES LABELS "unit;slow" ENVIRONMENT "OMP_NUM_THREADS=1")
  endif()
endforeach()

