cmake_minimum_required(VERSION 3.18...3.31)
project(torquewatch_kernels LANGUAGES CXX)

if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_ROOT)
find_package(nanobind CONFIG REQUIRED)

# The dynamics kernels are built once per instruction set, each as its own extension module
# (torquewatch._kernels_<isa>, its own nanobind domain) and each shaped for its register file: kBlock configurations
# per block (two vectors per loop in the batched unit) and the vector width of its hand-vectorized code. torquewatch/_kernels.py picks
# the widest one the CPU supports at import (cpuid), or the one TORQUEWATCH_ISA names. No -march=native: the wheel
# runs on any CPU of its architecture.
#   isa        flags                               block  vector bytes (per-sample unit / batched unit)
#   avx512     x86-64-v4 (AVX-512 F/BW/CD/DQ/VL)     16     32 / 64
#   avx2       x86-64-v3 (AVX2, FMA, BMI2)            8     32 / 32
#   baseline   the architecture's default (SSE2 on x86-64, NEON on aarch64)   8     16 / 16
# In the avx512 module the per-sample unit (_kernels.cpp) prefers 256-bit vectors and the batched one
# (_kernels_wide.cpp, calls of 64 rows or more) 512-bit: AVX-512 arithmetic lowers the core's clock for a while,
# and the Python code around a per-sample call would run slower too (measured: the contact particle filter's update
# 8 % faster at 256 bits, gravity at n = 1000 20 % faster at 512).
# fast-math lets GCC vectorize the kernels' loops; inputs are validated first (NaN/inf on the exponent bits).
set(TORQUEWATCH_COMMON_OPTIONS -O3 -ffast-math -fopenmp-simd -fno-trapping-math -Wno-psabi)
function(torquewatch_kernels isa arch_flags block narrow_bytes wide_bytes narrow_width wide_width)
  set(module _kernels_${isa})
  set(definitions TW_MODULE=${module} TW_ISA_NAME="${isa}" TW_BLOCK=${block})
  # the batched unit, compiled with its own vector width (an object library: per-target flags for one source)
  add_library(${module}_wide OBJECT src/torquewatch/_kernels_wide.cpp)
  set_target_properties(${module}_wide PROPERTIES POSITION_INDEPENDENT_CODE ON CXX_VISIBILITY_PRESET hidden)
  target_compile_features(${module}_wide PRIVATE cxx_std_17)
  target_include_directories(${module}_wide PRIVATE "${nanobind_ROOT}/../include" ${Python_INCLUDE_DIRS})
  target_compile_definitions(${module}_wide PRIVATE ${definitions} TW_VECTOR_BYTES=${wide_bytes})
  target_compile_options(${module}_wide PRIVATE ${TORQUEWATCH_COMMON_OPTIONS} ${arch_flags} ${wide_width})
  nanobind_add_module(${module} NB_STATIC NB_DOMAIN ${module} src/torquewatch/_kernels.cpp)
  target_sources(${module} PRIVATE $<TARGET_OBJECTS:${module}_wide>)
  target_compile_features(${module} PRIVATE cxx_std_17)
  target_compile_definitions(${module} PRIVATE ${definitions} TW_VECTOR_BYTES=${narrow_bytes})
  target_compile_options(${module} PRIVATE ${TORQUEWATCH_COMMON_OPTIONS} ${arch_flags} ${narrow_width})
  install(TARGETS ${module} LIBRARY DESTINATION torquewatch)
endfunction()

if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$")
  torquewatch_kernels(avx512 "-march=x86-64-v4" 16 32 64 "-mprefer-vector-width=256" "-mprefer-vector-width=512")
  torquewatch_kernels(avx2 "-march=x86-64-v3" 8 32 32 "-mprefer-vector-width=256" "-mprefer-vector-width=256")
  torquewatch_kernels(baseline "-march=x86-64" 8 16 16 "" "")
else()  # aarch64 and others: the portable kernels only (NEON's 128-bit vectors on aarch64; untested)
  torquewatch_kernels(baseline "" 8 16 16 "" "")
endif()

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
