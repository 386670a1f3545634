"""The loops of a compiled CPU kernel, from Warp's kernel cache: for each loop (a backward branch)
of the kernel's forward function, its instruction count, vector instructions, gathers, and the
vector stack traffic (spills and reloads: vector moves to or from rsp/rbp offsets).

    python tools/kernel_asm.py MODULE_PREFIX KERNEL_PREFIX [--all] [--cache DIR]

MODULE_PREFIX: the cached module's directory name without the hash, e.g.
warp_sshao.render.occlusion.sshao.lanes16 (the newest matching build is read); KERNEL_PREFIX: the
kernel's key, e.g. sample_sh_occlusion_16_3_lit. Needs objdump. Loops under 8 instructions are left out
unless --all. --cache: another kernel cache (a build for another CPU, e.g. compiled with
``-target-cpu skylake-avx512`` in place of ``-march=native``; such a build is read, not run).
"""
import argparse
import re
import subprocess
import sys
from pathlib import Path

import warp as wp

VEC = re.compile(r"\b(v\w+)\s+(.*)")
STACK = re.compile(r"\((%rsp|%rbp)\)")


def newest_object(prefix: str, cache: str | None) -> Path:
    root = Path(cache) if cache else Path(wp.config.kernel_cache_dir or "")
    dirs = sorted(root.glob(f"wp_{prefix}_*"), key=lambda p: p.stat().st_mtime)
    if not dirs:
        sys.exit(f"no cached build of {prefix} under {root}")
    objs = sorted(dirs[-1].glob("*.o"), key=lambda p: p.stat().st_mtime)  # one per CPU target: the newest
    if not objs:
        sys.exit(f"no object file in {dirs[-1]}")
    return objs[-1]


def function_lines(obj: Path, kernel: str) -> list[tuple[int, str]]:
    text = subprocess.run(["objdump", "-d", "--no-show-raw-insn", str(obj)], check=True, capture_output=True,
                          text=True).stdout
    out, inside = [], False
    for line in text.splitlines():
        if line.endswith(">:"):
            inside = line.split("<", 1)[1].startswith(kernel) and "_cpu_forward" in line
            continue
        m = re.match(r"\s*([0-9a-f]+):\s+(.*)", line)
        if inside and m:
            out.append((int(m.group(1), 16), m.group(2).strip()))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("module")
    ap.add_argument("kernel")
    ap.add_argument("--all", action="store_true")
    ap.add_argument("--cache", help="kernel cache directory (default: Warp's)")
    a = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    obj = newest_object(a.module, a.cache)
    lines = function_lines(obj, a.kernel)
    if not lines:
        sys.exit(f"no forward function {a.kernel}* in {obj}")
    addr = [x for x, _ in lines]
    print(f"{obj.name}: {a.kernel}, {len(lines)} instructions")
    for k, (x, ins) in enumerate(lines):
        m = re.match(r"j\w+\s+([0-9a-f]+)", ins)
        if not m:
            continue
        target = int(m.group(1), 16)
        if target > x or target not in addr:
            continue
        body = [i for y, i in lines[addr.index(target): k + 1]]
        if len(body) < 8 and not a.all:
            continue
        vec = [i for i in body if VEC.match(i)]
        stack_loads = [i for i in vec if STACK.search(i) and re.match(r"v(mov|broadcast)\w*\s+\S*\(%r[sb]p\),", i)]
        stack_stores = [i for i in vec if re.match(r"vmov\w*\s+%[xyz]mm\d+,\s*\S*\(%r[sb]p\)", i)]
        stack_other = [i for i in vec if STACK.search(i) and i not in stack_loads and i not in stack_stores]
        gathers = [i for i in body if i.startswith("vgather") or i.startswith("vpgather")]
        print(f"loop {target:#x}-{x:#x}: {len(body)} instructions, {len(vec)} vector, {len(gathers)} gathers, "
              f"stack: {len(stack_loads)} vector loads, {len(stack_stores)} vector stores, "
              f"{len(stack_other)} vector operands")


if __name__ == "__main__":
    main()
