"""Builds ``pillar_ext._C`` from ``csrc/``: the C++ (CPU) kernels always, the CUDA kernels
where torch has CUDA and ``nvcc`` is found.

Environment switches:
  PILLAR_EXT_WITH_CUDA=1|0   force the CUDA kernels on (fail if impossible) or off
  PILLAR_EXT_DEBUG=1         -O0 -g, device debug info, no fast math
  TORCH_CUDA_ARCH_LIST       the GPU architectures, e.g. "7.0;7.5;8.0;9.0" (torch's own switch)
  MAX_JOBS                   parallel compile jobs (torch's own switch)
"""

import glob
import os
import shutil

import torch
from setuptools import setup
from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension


def env_flag(name):
    """True / False when the variable is set to a yes / no word, None when unset or empty."""
    value = os.environ.get(name, "").strip().lower()
    if not value:
        return None
    return value not in ("0", "false", "no", "off")


def cuda_wanted():
    forced = env_flag("PILLAR_EXT_WITH_CUDA")
    nvcc = CUDA_HOME is not None and (
        os.path.exists(os.path.join(CUDA_HOME, "bin", "nvcc")) or shutil.which("nvcc") is not None
    )
    possible = torch.version.cuda is not None and nvcc
    if forced and not possible:
        raise RuntimeError(
            "PILLAR_EXT_WITH_CUDA=1 but the CUDA kernels cannot be built: "
            f"torch.version.cuda={torch.version.cuda!r}, CUDA_HOME={CUDA_HOME!r}. "
            "Install a CUDA build of torch and set CUDA_HOME to the toolkit that holds nvcc."
        )
    return possible if forced is None else forced


def wheel_cuda_includes():
    """Header folders of the pip-installed NVIDIA libraries (cublas, cusparse, ...).

    ATen's CUDA headers include them; CUDA wheels of torch ship them under
    site-packages/nvidia/cu*/include rather than in the toolkit. Searched last (-idirafter)
    so that the toolkit's own headers win.
    """
    try:
        import nvidia  # namespace package installed with CUDA builds of torch
    except ImportError:
        return []
    found = []
    for root in list(getattr(nvidia, "__path__", [])):
        found += sorted(glob.glob(os.path.join(root, "cu*", "include")))
        found += sorted(glob.glob(os.path.join(root, "*", "include")))
    return list(dict.fromkeys(found))


def extension():
    debug = bool(env_flag("PILLAR_EXT_DEBUG"))
    with_cuda = cuda_wanted()
    sources = ["csrc/ops.cpp"] + sorted(glob.glob("csrc/cpu/*.cpp"))
    opt = ["-O0", "-g"] if debug else ["-O3"]
    # No fused multiply-adds on the host: the CPU geometry kernels must round exactly as the
    # CUDA ones (which use explicit round-to-nearest intrinsics), also with -march=native or
    # on aarch64, where GCC would otherwise contract a * b + c.
    cxx = opt + ["-ffp-contract=off", f'-DPILLAR_EXT_TORCH_VERSION="{torch.__version__}"']
    link = []
    if torch.backends.openmp.is_available() and os.name != "nt":
        # at::parallel_for is a header template: our translation units must be built
        # with OpenMP for it to run in parallel.
        cxx.append("-fopenmp")
        link.append("-fopenmp")
    if not with_cuda:
        return CppExtension("pillar_ext._C", sources, extra_compile_args={"cxx": cxx},
                            extra_link_args=link)
    sources += sorted(glob.glob("csrc/cuda/*.cu"))
    cxx.append("-DPILLAR_EXT_WITH_CUDA")
    nvcc = opt + ["-DPILLAR_EXT_WITH_CUDA", "--expt-relaxed-constexpr",
                  f'-DPILLAR_EXT_TORCH_VERSION="{torch.__version__}"']
    nvcc += ["-G"] if debug else ["-lineinfo"]
    for inc in wheel_cuda_includes():
        cxx += ["-idirafter", inc]
        nvcc += ["-Xcompiler", f"-idirafter{inc}"]
    return CUDAExtension("pillar_ext._C", sources, extra_compile_args={"cxx": cxx, "nvcc": nvcc},
                         extra_link_args=link)


setup(
    ext_modules=[extension()],
    cmdclass={"build_ext": BuildExtension.with_options(no_python_abi_suffix=False)},
)
