# bench: one executable, marionette_bench, from bench_main.cpp and every bench_<family>.cpp (each
# registers its op runners). Cases and shapes live in cases.json, shared with pytorch_baseline.py.
find_package(nlohmann_json REQUIRED)
file(GLOB _bench_srcs CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bench_*.cpp)
add_executable(marionette_bench ${_bench_srcs})
target_link_libraries(marionette_bench PRIVATE marionette_build_flags nlohmann_json::nlohmann_json)
target_compile_definitions(marionette_bench PRIVATE MARIONETTE_BENCH_DIR="${CMAKE_CURRENT_SOURCE_DIR}")
