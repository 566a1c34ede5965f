# Host build of the firmware core and its tests: `make -C firmware test` (or cmake + ctest).
cmake_minimum_required(VERSION 3.16)
project(softtwin_firmware_host CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()

option(SOFTTWIN_SANITIZE "Also build the fuzz test with ASan + UBSan" ON)
set(SOFTTWIN_VECTORS "${CMAKE_CURRENT_SOURCE_DIR}/../protocol/serial/vectors.json"
    CACHE FILEPATH "Shared serial protocol test vectors")

set(CORE_SOURCES
  src/core/crc16.cpp
  src/core/frame.cpp
  src/core/valves.cpp
  src/core/controller.cpp
  src/core/imu_math.cpp)
set(WARNINGS -Wall -Wextra -Wshadow -Wconversion -Wno-sign-conversion)

add_library(softtwin_core STATIC ${CORE_SOURCES})
target_include_directories(softtwin_core PUBLIC include)
target_compile_options(softtwin_core PRIVATE ${WARNINGS})

# GoogleTest: Debian's prebuilt package, else the sources it installs.
find_package(GTest QUIET)
if(NOT GTest_FOUND)
  if(EXISTS /usr/src/googletest/CMakeLists.txt)
    set(INSTALL_GTEST OFF CACHE BOOL "" FORCE)
    add_subdirectory(/usr/src/googletest ${CMAKE_BINARY_DIR}/googletest EXCLUDE_FROM_ALL)
    add_library(GTest::gtest ALIAS gtest)
    add_library(GTest::gtest_main ALIAS gtest_main)
  else()
    message(FATAL_ERROR "GoogleTest not found: install libgtest-dev (Debian) or googletest")
  endif()
endif()

enable_testing()
include(GoogleTest)

set(TEST_SOURCES
  tests/test_frame.cpp
  tests/test_vectors.cpp
  tests/test_controller.cpp
  tests/test_valves.cpp
  tests/test_imu_math.cpp)

add_executable(firmware_tests ${TEST_SOURCES})
target_link_libraries(firmware_tests PRIVATE softtwin_core GTest::gtest_main)
target_compile_definitions(firmware_tests PRIVATE SOFTTWIN_VECTORS="${SOFTTWIN_VECTORS}")
target_compile_options(firmware_tests PRIVATE -Wall -Wextra)
gtest_discover_tests(firmware_tests DISCOVERY_TIMEOUT 30)

add_executable(firmware_fuzz tests/test_fuzz.cpp)
target_link_libraries(firmware_fuzz PRIVATE softtwin_core GTest::gtest_main)
target_compile_options(firmware_fuzz PRIVATE -Wall -Wextra)
add_test(NAME fuzz COMMAND firmware_fuzz)

if(SOFTTWIN_SANITIZE)
  # The same core sources again, instrumented: memory errors and UB abort the fuzz run.
  set(SAN -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
  add_executable(firmware_fuzz_asan tests/test_fuzz.cpp ${CORE_SOURCES})
  target_include_directories(firmware_fuzz_asan PRIVATE include)
  target_compile_options(firmware_fuzz_asan PRIVATE ${SAN})
  target_link_options(firmware_fuzz_asan PRIVATE ${SAN})
  target_link_libraries(firmware_fuzz_asan PRIVATE GTest::gtest_main)
  add_test(NAME fuzz_asan_ubsan COMMAND firmware_fuzz_asan)
endif()
