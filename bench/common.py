"""What every benchmark shares: the checkout on ``sys.path``, the environment line, the
rasterizer's stages by backend, one timer, one worker spawner and atomic JSON output.

Each script runs as ``python bench/X.py`` (Python puts bench/ on ``sys.path``, so
``import common`` works) and imports this module before any of the package: it puts this
checkout's root first on ``sys.path``, so the benchmarks measure the code beside them
without installing it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: whether torch's thread policy came from the caller's environment (gavatar_cl sets it
#: otherwise): a benchmark that starts other checkouts hands them only the caller's
OMP_WAIT_POLICY_GIVEN = "OMP_WAIT_POLICY" in os.environ

import gavatar_cl  # noqa: E402,F401  (before torch: it sets torch's OpenMP thread policy)

# isort: split
import torch  # noqa: E402

from gavatar_cl.avatar.fused import resolve_precision  # noqa: E402
from gavatar_cl.backend import stages  # noqa: E402,F401  (re-exported: the benches time each stage)
from gavatar_cl.cl import get_runtime  # noqa: E402
from gavatar_cl.data import io  # noqa: E402

RESULTS = ROOT / "bench" / "results"


# --- environment, paths, command line ---------------------------------------------------

def environment() -> dict:
    """Device, library versions and date, printed and stored with every result."""
    try:
        device = get_runtime().name
    except RuntimeError as exc:  # no OpenCL: the torch backend still runs
        device = f"none ({exc})"
    return {"opencl_device": device, "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
            # what network_precision="auto" (the default) means here
            "network_math_auto": resolve_precision("auto"),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}


def print_environment(env: dict) -> None:
    print(f"OpenCL device: {env['opencl_device']}")
    print(f"torch {env['torch']} ({env['torch_threads']} threads), Python {env['python']}, "
          f"{env['cpu_count']} CPUs, {env['date']}; the network's auto precision: "
          f"{env['network_math_auto']}")


def results_path(name: str, quick: bool) -> Path:
    """bench/results/NAME.json, or NAME_quick.json: a quick run never overwrites the real
    results."""
    return RESULTS / f"{name}{'_quick' if quick else ''}.json"


class BenchParser(argparse.ArgumentParser):
    """A benchmark's command line with the options every one has: ``--quick`` (a small run:
    what the tests run) and ``--json`` (default ``results_path(name, quick)``); with
    ``workers``, the hidden ``--worker SPEC`` that ``spawn`` passes."""

    def __init__(self, doc: str, name: str, quick_help: str, workers: bool = False):
        super().__init__(description=doc.split("\n\n")[0])
        self.name = name
        self.add_argument("--quick", action="store_true", help=quick_help)
        self.add_argument("--json", type=Path, default=None,
                          help=f"default bench/results/{name}.json, {name}_quick.json with "
                               "--quick")
        if workers:
            self.add_argument("--worker", metavar="SPEC", help=argparse.SUPPRESS)

    def parse_args(self, args=None, namespace=None):
        ns = super().parse_args(args, namespace)
        if ns.json is None:
            ns.json = results_path(self.name, ns.quick)
        return ns


def command(script: str, argv: list[str] | None) -> str:
    """The command line that made a result, as stored in its JSON and shown in the README."""
    return " ".join(["python", f"bench/{script}"] + (argv if argv is not None else sys.argv[1:]))


# --- timing -----------------------------------------------------------------------------

def median(xs: Iterable[float]) -> float:
    return float(statistics.median(xs))


def medians_ms(samples: dict[str, list[float]]) -> dict[str, float]:
    """{name: median in milliseconds} of {name: [seconds...]} (empty lists left out)."""
    return {k: 1e3 * median(v) for k, v in samples.items() if v}


def append(samples: dict[str, list[float]], values: dict[str, float]) -> None:
    """Add one measurement of each named value to ``samples``."""
    for k, v in values.items():
        samples.setdefault(k, []).append(v)


def time_calls(fns: dict[str, Callable[[], object]], repeat: int, warmup: int = 1,
               seconds: Callable[[object], float] | None = None) -> tuple[dict, dict]:
    """Seconds per call of each ``fns[name]()``: ``warmup`` untimed rounds (they build
    kernels, warm caches), then ``repeat`` rounds that call every function once in turn.
    Interleaving spreads the machine's slow spells (shared host, frequency changes) over
    all contenders instead of one of them. ``seconds(result)``, if given, measures a call
    instead of the wall clock (e.g. an OpenCL event's profiling times).
    Returns ({name: [seconds...]}, {name: its last result})."""
    out: dict[str, object] = {}
    for _ in range(warmup):
        for name, fn in fns.items():
            out[name] = fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            out[name] = fn()
            dt = time.perf_counter() - t0
            times[name].append(dt if seconds is None else seconds(out[name]))
    return times, out


# --- workers in their own processes -----------------------------------------------------

class WorkerError(RuntimeError):
    """A worker process exited non-zero (a negative code is the signal that killed it:
    -9 is usually the kernel's out-of-memory killer)."""

    def __init__(self, what: str, returncode: int, stderr: str):
        self.returncode = returncode
        self.last_line = (stderr.strip().splitlines() or ["(no output)"])[-1][-500:]
        super().__init__(f"worker {what} failed (exit {returncode}):\n{stderr[-4000:]}")


def spawn(script: str, what: str, env: dict | None = None, **spec) -> dict:
    """Run ``python SCRIPT --worker SPEC`` in a fresh process (its own peak memory, its own
    OpenCL context) and return the dict it printed last (see ``serve``); ``spec`` is
    passed as JSON, ``env`` adds environment variables. Raises WorkerError naming ``what``
    if it fails."""
    cmd = [sys.executable, script, "--worker", json.dumps(spec)]
    out = subprocess.run(cmd, capture_output=True, text=True,
                         env=dict(os.environ, **env) if env else None)
    if out.returncode != 0:
        raise WorkerError(what, out.returncode, out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def serve(spec: str, worker: Callable[..., dict]) -> int:
    """The worker side of ``spawn``: ``worker(**spec)``'s dict printed as the last line."""
    print(json.dumps(worker(**json.loads(spec))))
    return 0


# --- output -----------------------------------------------------------------------------

def write_json(path: str | Path, data: dict) -> Path:
    """Write ``data`` to ``path`` atomically (the package's temp file + rename), keys in the
    order the benchmark made them (the README's rows follow it)."""
    io.write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())
    return Path(path)
