# Builds the pillar_ext operator library as a plain shared library, for C++ users and IDEs:
#   cmake -S . -B build-cmake -DCMAKE_PREFIX_PATH="$(python -c 'import torch; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build-cmake -j
# then, from Python: torch.ops.load_library("build-cmake/libpillar_ext.so").
# The Python package builds the same sources through setup.py instead.
cmake_minimum_required(VERSION 3.18)
project(pillar_ext LANGUAGES CXX)

option(PILLAR_EXT_WITH_CUDA "Build the CUDA kernels" OFF)
if(PILLAR_EXT_WITH_CUDA)
  enable_language(CUDA)
endif()

if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Torch REQUIRED)
# Match the standard torch's own extensions use: C++20 from torch 2.13, C++17 before
# (which older toolchains such as CUDA 11 need).
if(Torch_VERSION VERSION_GREATER_EQUAL 2.13)
  set(CMAKE_CXX_STANDARD 20)
else()
  set(CMAKE_CXX_STANDARD 17)
endif()
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CUDA_STANDARD ${CMAKE_CXX_STANDARD})
find_package(OpenMP)

file(GLOB CPU_SOURCES CONFIGURE_DEPENDS csrc/cpu/*.cpp)
set(SOURCES csrc/ops.cpp ${CPU_SOURCES})
if(PILLAR_EXT_WITH_CUDA)
  file(GLOB CUDA_SOURCES CONFIGURE_DEPENDS csrc/cuda/*.cu)
  list(APPEND SOURCES ${CUDA_SOURCES})
endif()

add_library(pillar_ext SHARED ${SOURCES})
target_include_directories(pillar_ext PRIVATE csrc)
target_compile_definitions(pillar_ext PRIVATE PILLAR_EXT_NO_PYTHON
  PILLAR_EXT_TORCH_VERSION="${Torch_VERSION}")
if(PILLAR_EXT_WITH_CUDA)
  target_compile_definitions(pillar_ext PRIVATE PILLAR_EXT_WITH_CUDA)
endif()
# Host code must not fuse multiply-adds (bit-identical CPU and CUDA geometry; see setup.py).
target_compile_options(pillar_ext PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-ffp-contract=off>)
target_link_libraries(pillar_ext PRIVATE ${TORCH_LIBRARIES})
if(OpenMP_CXX_FOUND)
  target_link_libraries(pillar_ext PRIVATE OpenMP::OpenMP_CXX)
endif()
