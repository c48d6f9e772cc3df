# A firmware-style consumer of the installed C library:
#   rtalloc codegen --c --float --out fw && cmake -S fw -B fw/build -DRTALLOC_SINGLE_PRECISION=ON
#   cmake --build fw/build && cmake --install fw/build --prefix /opt/rtalloc
#   cmake -S examples/firmware -B build -DCMAKE_PREFIX_PATH=/opt/rtalloc && cmake --build build
cmake_minimum_required(VERSION 3.15)
project(rtalloc_firmware_example C)
find_package(rtalloc 0.1 REQUIRED)
add_executable(allocation_task main.c)
target_link_libraries(allocation_task rtalloc::rtalloc)
