"""Does a change to the CUDA sources change the device code? Compares the PTX of every
``csrc/cuda/*.cu`` of two source trees, without a GPU.

    git worktree add --detach /tmp/before HEAD~1
    TORCH_PY=/path/to/cuda-torch/python python tools/compare_ptx.py /tmp/before .
    python tools/compare_ptx.py /tmp/before . --files scatter_max.cu --archs sm_90

For a change meant to be behaviour-neutral (formatting, comments, renames of host code): if
every kernel's PTX is identical, the device code is the same program, so CUDA test runs on
the old sources still speak for the new ones. Each file is compiled by ``nvcc -ptx`` with
torch's flags and includes (those of ``tools/check_sm70.py``) for each ``--archs`` target,
then compared after removing what carries no behaviour: comments, ``.loc`` / ``.file``
line directives, and the two per-compile ids nvcc puts in internal-linkage symbol names
(hashes and a per-process number).

What "identical" proves: the kernels, as this nvcc generates them for these targets, are
the same instructions. What it does not: host code (launch configuration, argument checks,
``ops.cpp``), which the CPU suite and the CUDA build's tests exercise; other compilers or
targets. "different" says only that the PTX differs (a real change, or an nvcc naming
detail this normalisation misses): look at the diff (``--show``).

Needs ``nvcc`` and a CUDA build of torch for the headers (``TORCH_PY``; CI's CUDA step
installs one).
"""

from __future__ import annotations

import argparse
import difflib
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import check_sm70  # the torch flags and includes of the sm_70 check


def normalised_ptx(text: str) -> list[str]:
    """PTX lines without comments, line directives or per-compile symbol ids."""
    text = re.sub(r"//.*", "", text)
    # Internal-linkage names carry "_cu_<hash>_<id>", both different per compile; the id is
    # the digits that every occurrence of that hash shares (a mangled length may follow).
    for file_hash in set(re.findall(r"_cu_([0-9a-f]{8})_\d", text)):
        uid = os.path.commonprefix(re.findall(rf"_cu_{file_hash}_(\d+)", text))
        text = text.replace(f"_cu_{file_hash}_{uid}", "_cu_ID_")
    # ... and a hash of the source's path before the file name.
    text = re.sub(r"(_INTERNAL|_GLOBAL__N_)_[0-9a-f]{8}_", r"\1_HASH_", text)
    lines = (line.strip() for line in text.splitlines())
    return [line for line in lines if line and not line.startswith((".loc", ".file"))]


def ptx_of(nvcc: str, flags: list[str], tree: Path, source: Path, arch: str, work: Path) -> list[str]:
    out = work / f"{abs(hash(str(tree)))}_{source.stem}_{arch}.ptx"
    result = subprocess.run(
        [nvcc, *flags, f"-I{tree / 'csrc'}", f"-arch={arch}", "-ptx", str(source), "-o", str(out)],
        capture_output=True,
        text=True,
    )
    if result.returncode != 0:
        sys.exit(f"compare_ptx: nvcc failed on {source}:\n{result.stderr[-3000:]}")
    return normalised_ptx(out.read_text())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path, help="source tree before the change")
    parser.add_argument("after", type=Path, help="source tree after the change")
    parser.add_argument("--files", nargs="+", help="only these csrc/cuda files (default: every .cu of 'before')")
    parser.add_argument("--archs", nargs="+", default=["sm_90", "compute_75"], help="nvcc -arch targets")
    parser.add_argument("--nvcc", default=os.environ.get("NVCC", "/usr/local/cuda/bin/nvcc"))
    parser.add_argument("--show", type=int, default=0, metavar="N", help="print the first N diff lines of a difference")
    args = parser.parse_args(argv)

    torch_py = os.environ.get("TORCH_PY", sys.executable)
    own_csrc = f"-I{check_sm70.CSRC}"
    flags = [f for f in check_sm70.torch_nvcc_flags(torch_py) if f != own_csrc]
    names = args.files or sorted(p.name for p in (args.before / "csrc" / "cuda").glob("*.cu"))
    if not names:
        sys.exit(f"compare_ptx: no csrc/cuda/*.cu under {args.before}")
    missing = [n for n in names if not (args.after / "csrc" / "cuda" / n).exists()]
    if missing:
        sys.exit(f"compare_ptx: {args.after} has no csrc/cuda/{missing[0]}")
    different = 0
    with tempfile.TemporaryDirectory(prefix="compare_ptx_") as tmp:
        work = Path(tmp)
        for name in names:
            for arch in args.archs:
                old = ptx_of(args.nvcc, flags, args.before, args.before / "csrc" / "cuda" / name, arch, work)
                new = ptx_of(args.nvcc, flags, args.after, args.after / "csrc" / "cuda" / name, arch, work)
                same = old == new
                different += not same
                print(f"{name:28s} {arch:11s} {len(old):6d} PTX lines  {'identical' if same else 'DIFFERENT'}")
                if not same and args.show:
                    diff = difflib.unified_diff(old, new, "before", "after", lineterm="", n=1)
                    print("\n".join(line[:200] for line in list(diff)[: args.show]))
    print("compare_ptx: identical device code" if not different else f"compare_ptx: {different} PTX file(s) differ")
    return 1 if different else 0


if __name__ == "__main__":
    sys.exit(main())
