cmake_minimum_required(VERSION 3.18...3.31)
project(torquewatch_kernels LANGUAGES CXX)

# Built for the host CPU by default (SIMD over particles); set -DTORQUEWATCH_NATIVE=OFF
# (e.g. `pip install . -Ccmake.define.TORQUEWATCH_NATIVE=OFF`) for a portable build.
option(TORQUEWATCH_NATIVE "Compile the kernels for the host CPU (-march=native)" ON)

if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_ROOT)
find_package(nanobind CONFIG REQUIRED)

nanobind_add_module(_kernels NB_STATIC src/torquewatch/_kernels.cpp)
target_compile_features(_kernels PRIVATE cxx_std_17)
# fast-math lets GCC vectorize sin/cos (glibc libmvec); inputs are validated in Python first.
target_compile_options(_kernels PRIVATE -O3 -ffast-math -fopenmp-simd -fno-trapping-math -mprefer-vector-width=512)
if(TORQUEWATCH_NATIVE)
  target_compile_options(_kernels PRIVATE -march=native)
endif()
install(TARGETS _kernels LIBRARY DESTINATION torquewatch)
