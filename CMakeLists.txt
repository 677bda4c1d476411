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

nanobind_add_module(_kernels NB_STATIC src/torquewatch/_kernels.cpp src/torquewatch/_kernels_wide.cpp)
target_compile_features(_kernels PRIVATE cxx_std_17)
# fast-math lets GCC vectorize sin/cos (glibc libmvec); inputs are validated in Python first.
target_compile_options(_kernels PRIVATE -O3 -ffast-math -fopenmp-simd -fno-trapping-math -mprefer-vector-width=256)
# the batched kernels (many configurations or particles per call) use 512-bit vectors where the CPU has them; the
# per-sample ones 256-bit: AVX-512 arithmetic lowers the core's clock, and the Python code around a per-sample call
# would run slower too (measured: the contact particle filter's update 8 % faster at 256 bits, gravity at n = 1000
# 20 % faster at 512)
set_source_files_properties(src/torquewatch/_kernels_wide.cpp PROPERTIES COMPILE_OPTIONS "-mprefer-vector-width=512")
if(TORQUEWATCH_NATIVE)
  target_compile_options(_kernels PRIVATE -march=native)
else()
  # the inline helpers that pass 256/512-bit vectors (Vec in _chain.hpp) are never called across the ABI
  target_compile_options(_kernels PRIVATE -Wno-psabi)
endif()
install(TARGETS _kernels LIBRARY DESTINATION torquewatch)

# The simulated arm's servo loop (torquewatch.sim._servo) calls MuJoCo's C API: the headers and library of the
# `mujoco` wheel pinned in [build-system] (the same version as the runtime's), found without importing it.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
          "import importlib.util as u; print(u.find_spec('mujoco').submodule_search_locations[0])"
  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE MUJOCO_PACKAGE_DIR RESULT_VARIABLE mujoco_found)
file(GLOB MUJOCO_LIBRARY "${MUJOCO_PACKAGE_DIR}/libmujoco.so.*")
if(NOT mujoco_found EQUAL 0 OR NOT MUJOCO_LIBRARY)
  message(FATAL_ERROR "the mujoco wheel (headers and libmujoco) was not found in the build environment")
endif()
nanobind_add_module(_servo NB_STATIC src/torquewatch/sim/_servo.cpp)
target_compile_features(_servo PRIVATE cxx_std_17)
target_include_directories(_servo PRIVATE "${MUJOCO_PACKAGE_DIR}/include")
target_link_libraries(_servo PRIVATE "${MUJOCO_LIBRARY}")
# no fast-math: the loop reproduces the Python servo to rounding; the library is the installed mujoco package's
target_compile_options(_servo PRIVATE -O2 -fno-math-errno -ffp-contract=off)
set_target_properties(_servo PROPERTIES INSTALL_RPATH "$ORIGIN/../../mujoco" BUILD_WITH_INSTALL_RPATH ON)
install(TARGETS _servo LIBRARY DESTINATION torquewatch/sim)
