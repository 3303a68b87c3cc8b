# The marionette command (a thin shell over include/marionette/pipeline). CLI11 (Debian libcli11-dev)
# parses the arguments: subcommands with --help, typed options and clear errors, header-only.
find_package(CLI11 REQUIRED)
find_package(nlohmann_json REQUIRED)
# marionette.cpp: main and the stage-1 subcommands; cli_dynamics.cpp: train-dynamics, generate, interpolate;
# cli_retarget.cpp: retarget. Built as one unity translation unit: each file instantiates the same
# float models, ops and kernels (~150 s of -O3 each), so three TUs cost ~3x the compile time of one, and a
# fresh build (CI) runs many targets in parallel anyway.
add_executable(marionette_cli marionette.cpp cli_dynamics.cpp cli_retarget.cpp)
set_target_properties(marionette_cli PROPERTIES OUTPUT_NAME marionette UNITY_BUILD ON UNITY_BUILD_BATCH_SIZE 0)
target_link_libraries(marionette_cli PRIVATE marionette_build_flags marionette_assimp CLI11::CLI11 nlohmann_json::nlohmann_json)
install(TARGETS marionette_cli RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})

# The dynamics module's quality run (a long run, not a test; docs/DYNAMICS.md): not installed.
add_executable(marionette_dynamics_quality dynamics_quality.cpp)
target_link_libraries(marionette_dynamics_quality PRIVATE marionette_build_flags CLI11::CLI11 nlohmann_json::nlohmann_json)

# The marionette command end to end on a tiny run: synth -> train-skeleton -> skeleton -> eval, plus the
# bad-input paths (each must fail with a message naming the file, and leave no output folder).
if(MARIONETTE_BUILD_TESTS)
  if(MARIONETTE_ASSIMP AND assimp_FOUND)
    set(_import 1)
  else()
    set(_import 0)
  endif()
  add_test(NAME cli_smoke COMMAND ${CMAKE_COMMAND} -DCLI=$<TARGET_FILE:marionette_cli> -DIMPORT=${_import}
           -DWORK=${CMAKE_BINARY_DIR}/tests/cli_smoke -P ${PROJECT_SOURCE_DIR}/tests/cli_smoke.cmake)
  set_tests_properties(cli_smoke PROPERTIES LABELS cli ENVIRONMENT "OMP_NUM_THREADS=2" TIMEOUT 600)
endif()
