# A separate project that uses an installed marionette, as an application would.
cmake_minimum_required(VERSION 3.21)
project(marionette_consumer LANGUAGES CXX)
find_package(marionette 0.1 REQUIRED)
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE marionette::marionette)
