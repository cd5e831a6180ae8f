"""Where a compiled fit's time goes, kernel by kernel: Linux ``perf`` on a running fit, with the numba kernels named.

A child process warms a task's fit up (the kernels compiled or loaded from the numba cache), writes a perf
map of every compiled numba function it holds (``/tmp/perf-PID.map``: their addresses from numba, their
extents from each function's own object code) and then runs the fit again and again; the parent samples it
with ``perf record -p`` for a few seconds and prints ``perf report``'s self-time shares, the kernels named
by their Python names (numba's mangling cut off) and, as "numba reference counts", the time in numba's
atomic NRT_incref / NRT_decref (they live in an unnamed piece of numba's runtime: the script finds them by
address). Python's own frames show as the interpreter's functions.

The perf map needs the functions' object code, which numba keeps only for what it compiled in this process:
the child compiles into an empty numba cache of its own (a cold compile, ~1 minute) unless --warm is given,
when the kernels that load from the cache show as unnamed JIT addresses.

    python benchmarks/kernel_profile.py [--task cartpole] [--backend cubature] [--seconds 8] [--top 30]

Needs ``perf`` (linux-tools) with permission to attach (perf_event_paranoid <= 1, or root).
"""

from __future__ import annotations

import argparse
import collections
import gc
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time


def write_perf_map() -> int:
    """/tmp/perf-PID.map for every numba overload of this process that has its object code: rows written."""
    from numba.core.registry import CPUDispatcher

    rows, seen = [], set()
    for obj in gc.get_objects():
        if not isinstance(obj, CPUDispatcher):
            continue
        for cres in list(obj.overloads.values()):
            library = cres.library
            if id(library) in seen:
                continue
            seen.add(id(library))
            try:
                name = cres.fndesc.llvm_func_name
                address = library.get_pointer_to_function(name)
                blob = library.serialize_using_object_code()[2][0]
            except Exception:  # loaded from the cache: no object code kept
                continue
            with tempfile.NamedTemporaryFile(suffix=".o", delete=False) as handle:
                handle.write(blob)
            listing = subprocess.run(["nm", "-S", "--defined-only", handle.name], capture_output=True,
                                     text=True).stdout
            os.unlink(handle.name)
            symbols = {}
            for line in listing.splitlines():
                parts = line.split()
                if len(parts) == 4 and parts[2] in "tT":
                    symbols[parts[3]] = (int(parts[0], 16), int(parts[1], 16))
            if name in symbols:
                base = address - symbols[name][0]
                rows.extend((base + offset, size, symbol) for symbol, (offset, size) in symbols.items())
    with open(f"/tmp/perf-{os.getpid()}.map", "w") as handle:
        handle.writelines(f"{a:x} {size:x} {symbol}\n" for a, size, symbol in rows)
    return len(rows)


def child(task_name: str, backend: str, ready: str) -> None:
    import i2c_fg as i2c

    solver = i2c.I2C(i2c.tasks.make(task_name), inference=backend)
    solver.fit(iterations=2, refine=0, polish=0)
    gc.collect()
    rows = write_perf_map()

    from numba.core.runtime import nrt
    incref = nrt.rtsys.library.get_pointer_to_function("NRT_incref")
    with open(ready, "w") as handle:
        handle.write(f"{rows} {incref}\n")
    while True:
        solver.fit(iterations=30, refine=0, polish=0)


def short(symbol: str) -> str:
    """A numba symbol's Python name: _ZN6i2c_fg7kernels7qr_intoB4v208B40c8tJTI... -> i2c_fg.kernels.qr_into
    (the length-prefixed names after _ZN, up to numba's B... suffixes); any other symbol as it is."""
    prefix = "cfunc." if symbol.startswith("cfunc.") else ""
    body = symbol[len(prefix):]
    if not body.startswith("_ZN"):
        return symbol
    parts, i = [], 3
    while i < len(body) and body[i].isdigit():
        j = i
        while j < len(body) and body[j].isdigit():
            j += 1
        n = int(body[i:j])
        parts.append(body[j:j + n].replace("_3clocals_3e", "<locals>"))
        i = j + n
    return prefix + ".".join(parts) if parts else symbol


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="cartpole")
    parser.add_argument("--backend", default="cubature")
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--warm", action="store_true", help="use the shared numba cache (kernels unnamed)")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    if shutil.which("perf") is None:
        sys.exit("kernel_profile.py needs Linux perf (linux-tools) on the PATH")
    work = tempfile.mkdtemp(prefix="kernel_profile_")
    ready, data = os.path.join(work, "ready"), os.path.join(work, "perf.data")
    env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "1"))
    if not args.warm:
        env["NUMBA_CACHE_DIR"] = os.path.join(work, "numba")
    print(f"{args.task}, {args.backend}: compiling and warming up ...", flush=True)
    proc = subprocess.Popen([sys.executable, __file__, "--child", args.task, args.backend, ready], env=env)
    try:
        while not os.path.exists(ready):
            if proc.poll() is not None:
                sys.exit("the profiled fit stopped before it was ready")
            time.sleep(0.5)
        time.sleep(0.5)
        rows, incref = (int(v) for v in open(ready).read().split())
        subprocess.run(["perf", "record", "-q", "-F", "4000", "-p", str(proc.pid), "-o", data, "--", "sleep",
                        str(args.seconds)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        report = subprocess.run(["perf", "report", "-i", data, "--no-children", "--sort", "symbol", "--stdio",
                                 "-q", "-g", "none"], capture_output=True, text=True, check=True).stdout
    finally:
        proc.kill()
        proc.wait()
    shares: collections.Counter = collections.Counter()
    for line in report.splitlines():
        match = re.match(r"\s*([\d.]+)%\s+\[\.\]\s+(\S+)", line)
        if not match:
            continue
        share, symbol = float(match.group(1)), match.group(2)
        if symbol.startswith("0x") and 0 <= int(symbol, 16) - incref < 32:  # NRT_incref, NRT_decref
            name = "numba reference counts (NRT_incref / NRT_decref)"
        else:
            name = short(symbol)
        shares[name] += share
    print(f"{rows} compiled functions named; perf samples over {args.seconds:g} s of "
          f"`I2C(tasks.make({args.task!r}), inference={args.backend!r}).fit(iterations=30)` in a loop:")
    print("| self time % | function |\n|---|---|")
    for name, share in shares.most_common(args.top):
        print(f"| {share:5.2f} | {name} |")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
