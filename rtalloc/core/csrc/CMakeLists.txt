# Standalone rtalloc embedded allocator: generated OSQP workspace + the C SQP.
cmake_minimum_required(VERSION 3.15)
project(rtalloc_embedded C)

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
  target_include_directories(${lib} PUBLIC . ${OSQP_INCLUDES})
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
