# Standalone rtalloc embedded allocator: generated OSQP workspace + the C SQP.
cmake_minimum_required(VERSION 3.15)
# The version is the header's (RTALLOC_VERSION), which is the Python package's.
file(STRINGS ${CMAKE_CURRENT_SOURCE_DIR}/rtalloc_embedded.h RTALLOC_VERSION_LINE
     REGEX "^#define RTALLOC_VERSION \"")
string(REGEX REPLACE ".*\"(.*)\".*" "\\1" RTALLOC_VERSION "${RTALLOC_VERSION_LINE}")
project(rtalloc_embedded VERSION ${RTALLOC_VERSION} LANGUAGES C)

option(RTALLOC_SINGLE_PRECISION "float instead of double (the OSQP workspace must match)" OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

file(GLOB OSQP_SOURCES osqp/src/*.c)
set(OSQP_INCLUDES osqp/inc/public osqp/inc/private osqp)

# Without the SQP sources (rtalloc codegen without --c) only the QP back end is built.
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/rtalloc_sqp.c)
  set(RTALLOC_SQP_SOURCES rtalloc_sqp.c rtalloc_default.c)
  set(RTALLOC_SHARED_EXTRA rtalloc_timing.c)
endif()

# The embedded library: no dynamic memory, no libc beyond libm.
add_library(rtalloc_embedded STATIC ${OSQP_SOURCES} osqp/workspace.c rtalloc_qp.c
            ${RTALLOC_SQP_SOURCES})
# For Python (ctypes): the same code plus a timing helper.
add_library(rtalloc_embedded_shared SHARED ${OSQP_SOURCES} osqp/workspace.c rtalloc_qp.c
            ${RTALLOC_SQP_SOURCES} ${RTALLOC_SHARED_EXTRA})
foreach(lib rtalloc_embedded rtalloc_embedded_shared)
  target_include_directories(${lib} PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>)
  target_include_directories(${lib} PRIVATE ${OSQP_INCLUDES})
  target_link_libraries(${lib} PUBLIC m)
  # No fused multiply-adds: the same bits as the Python engine on every host (x86-64, aarch64).
  if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
    target_compile_options(${lib} PRIVATE -ffp-contract=off)
  endif()
  if(RTALLOC_SINGLE_PRECISION)
    target_compile_definitions(${lib} PUBLIC RTALLOC_SINGLE_PRECISION)
  endif()
endforeach()

if(RTALLOC_SQP_SOURCES)
  add_executable(rtalloc_replay rtalloc_replay.c)
  target_link_libraries(rtalloc_replay rtalloc_embedded)
endif()

# ---- tests and checks (an `rtalloc codegen` folder holds rtalloc_test.c) ------------------
option(RTALLOC_BUILD_TESTS "build the C unit tests (rtalloc_test, run by ctest)" OFF)
option(RTALLOC_STRICT_WARNINGS
       "-Wall -Wextra -Wconversion -Wdouble-promotion -Wshadow -Werror on rtalloc's own C" OFF)
option(RTALLOC_SANITIZE "build everything with AddressSanitizer and UBSan (host only)" OFF)
option(RTALLOC_STACK_USAGE "write each function's stack use (-fstack-usage, .su files)" OFF)

set(RTALLOC_OWN_SOURCES rtalloc_qp.c ${RTALLOC_SQP_SOURCES})
if(RTALLOC_BUILD_TESTS AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/rtalloc_test.c)
  list(APPEND RTALLOC_OWN_SOURCES rtalloc_test.c)
endif()
if(RTALLOC_STRICT_WARNINGS)
  set_source_files_properties(${RTALLOC_OWN_SOURCES} PROPERTIES COMPILE_OPTIONS
    "-Wall;-Wextra;-Wconversion;-Wdouble-promotion;-Wshadow;-Werror")
endif()
if(RTALLOC_SANITIZE)
  foreach(lib rtalloc_embedded rtalloc_embedded_shared)
    target_compile_options(${lib} PUBLIC -fsanitize=address,undefined -fno-sanitize-recover=all
                           -fno-omit-frame-pointer)
    target_link_options(${lib} PUBLIC -fsanitize=address,undefined)
  endforeach()
endif()
if(RTALLOC_STACK_USAGE)
  target_compile_options(rtalloc_embedded PRIVATE -fstack-usage)
endif()
if(RTALLOC_BUILD_TESTS AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/rtalloc_test.c)
  enable_testing()
  add_executable(rtalloc_test rtalloc_test.c)
  target_link_libraries(rtalloc_test rtalloc_embedded)
  # One CTest test per group, so that a failure names its group; the random-command groups
  # (10,000 allocations each, KKT-checked) are labelled slow: ctest -LE slow skips them.
  foreach(group random_fixed_yaw random_free_yaw invalid_input limits deadline baked_entry_point)
    add_test(NAME rtalloc_${group} COMMAND rtalloc_test ${group})
    set_tests_properties(rtalloc_${group} PROPERTIES LABELS fast)
  endforeach()
  set_tests_properties(rtalloc_random_fixed_yaw rtalloc_random_free_yaw PROPERTIES LABELS slow)
  # The fixed sequence that tests/test_c_library.py compares between float and double.
  add_test(NAME rtalloc_fixed_sequence COMMAND rtalloc_test --dump)
  set_tests_properties(rtalloc_fixed_sequence PROPERTIES LABELS fast)
endif()

# ---- the CMake package: find_package(rtalloc) gives rtalloc::rtalloc ----------------------
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
add_library(rtalloc::rtalloc ALIAS rtalloc_embedded)
set_target_properties(rtalloc_embedded PROPERTIES EXPORT_NAME rtalloc)
target_include_directories(rtalloc_embedded INTERFACE
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/rtalloc>)
install(TARGETS rtalloc_embedded EXPORT rtallocTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(FILES rtalloc_embedded.h rtalloc_params.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/rtalloc)
install(EXPORT rtallocTargets NAMESPACE rtalloc:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/rtalloc)
file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/rtallocConfig.cmake
  "include(\${CMAKE_CURRENT_LIST_DIR}/rtallocTargets.cmake)\n")
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/rtallocConfigVersion.cmake
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/rtallocConfig.cmake
  ${CMAKE_CURRENT_BINARY_DIR}/rtallocConfigVersion.cmake DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/rtalloc)
