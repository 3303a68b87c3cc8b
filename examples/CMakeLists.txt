# examples: one executable per examples/*.cpp, each run by ctest as a smoke test
file(GLOB _examples CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/[0-9]*.cpp)
foreach(src ${_examples})
  get_filename_component(name ${src} NAME_WE)
  add_executable(example_${name} ${src})
  target_link_libraries(example_${name} PRIVATE marionette_build_flags)
  add_test(NAME example_${name} COMMAND example_${name})
  set_tests_properties(example_${name} PROPERTIES LABELS example ENVIRONMENT "OMP_NUM_THREADS=2")
endforeach()
