"""What the benchmarks share: where results go, the machine and the command behind a
figure, a prepared sample and a GQSM run on it, and a git worktree of a base commit.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

#: The repository root (the folder that holds benchmarks/).
ROOT = Path(__file__).resolve().parent.parent

#: Environment variable naming another folder for the JSON results (the smoke test
#: sets it to a temporary folder); unset, results go to benchmarks/results/.
RESULTS_ENV = "GRANULAR_BENCHMARK_RESULTS"


def results_dir() -> Path:
    """The folder of the JSON results: ``$GRANULAR_BENCHMARK_RESULTS`` if set, else
    benchmarks/results/ (git-ignored). Created if missing."""
    folder = Path(os.environ.get(RESULTS_ENV) or ROOT / "benchmarks" / "results")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def result_path(name: str) -> Path:
    """``name`` (a file name such as ``gqsm_events.json``) in :func:`results_dir`."""
    return results_dir() / name


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON to ``path`` (its folder created), atomically: a
    benchmark stopped mid-write leaves the previous file. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    tmp.replace(path)
    return path


def machine() -> dict[str, Any]:
    """The machine a figure was measured on: CPU model, cores, memory, platform, Python,
    numpy and Taichi versions, and the load average."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    import numpy as np
    import taichi as ti

    out: dict[str, Any] = {"cpu": cpu, "cores": os.cpu_count(),
                           "platform": platform.platform(),
                           "python": platform.python_version(), "numpy": np.__version__,
                           "taichi": ".".join(map(str, ti.__version__)),
                           "load_average": list(os.getloadavg())}
    with contextlib.suppress(ValueError, OSError, AttributeError):
        out["memory_gib"] = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return out


def command(module: str, argv: list[str] | None) -> str:
    """The command line that reproduces a run: ``python -m module argv...``."""
    args = sys.argv[1:] if argv is None else argv
    return " ".join(["python", "-m", module, *args])


def option_overrides(items: list[str]) -> dict[str, Any]:
    """``NAME=VALUE`` strings (of ``--option``) as a dict, each value an int, else a float,
    else the string; ValueError naming an item without ``=``."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--option expects NAME=VALUE, got {item!r}")
        value: Any = text
        for cast in (int, float):
            with contextlib.suppress(ValueError):
                value = cast(text)
                break
        out[name] = value
    return out


def steps(q_max: float, dq: float, q0: float = 0.0) -> list[float]:
    """The targets q0 + k dq, k = 1 ... round((q_max - q0) / dq), of a run in steps."""
    return [q0 + k * dq for k in range(1, int(round((q_max - q0) / dq)) + 1)]


def run_to(driver: Any, q_max: float, dq: float = 1e-3) -> list:
    """Advance ``driver`` from its q to ``q_max`` in steps of ``dq``; its events."""
    return [ev for q in steps(q_max, dq, float(driver.q)) for ev in driver.advance(q)]


@functools.cache
def sample(n: int, seed: int) -> Any:
    """prepare(n, seed), made once per process (prepare is deterministic and a Packing's
    arrays are read-only, so benchmarks in one process can share it)."""
    from granular.prepare import prepare

    return prepare(n, seed=seed)


def place_sample(folder: str | Path, spec: Any) -> None:
    """Save :func:`sample` of ``spec`` (a granular.ensemble.SampleSpec) where an ensemble
    folder keeps it, so that a run in ``folder`` loads it instead of preparing it again."""
    from granular.ensemble import sample_path

    path = sample_path(Path(folder), spec)
    path.parent.mkdir(parents=True, exist_ok=True)
    sample(spec.n, spec.seed).save(path)


def loaded_gqsm(n: int, seed: int, q_start: float = 0.0, dq: float = 1e-3,
                **options: Any) -> tuple[Any, Any, Any]:
    """prepare(n, seed), the biaxial path on it, and a GQSM driver (``options``) reset on
    it and run to ``q_start`` in steps of ``dq``: (packing, loading, driver)."""
    from granular.drivers.gqsm import GQSMDriver
    from granular.loading.biaxial import Biaxial

    packing = sample(n, seed)
    loading = Biaxial.on(packing)
    driver = GQSMDriver(**options)
    driver.reset(packing, loading)
    if q_start > 0:
        run_to(driver, q_start, dq)
    return packing, loading, driver


def work(driver: Any) -> float:
    """The work function W = f1 L1 + f2 L2 of the walls at the driver's state (f the wall
    forces of the loading at q, L the box lengths: the quantity GQSM lowers, docs/gqsm.md)."""
    f1, f2 = driver.loading.wall_forces(driver.q)
    return float(f1 * driver.u[-2] + f2 * driver.u[-1])


@contextlib.contextmanager
def base_worktree(commit: str) -> Iterator[Path]:
    """A temporary git worktree of ``commit`` of this repository (detached), removed on
    exit: the base a benchmark compares this tree against in the same run."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base),
                        commit], check=True, capture_output=True)
        try:
            yield base
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(base)], check=False, capture_output=True)


def run_in_tree(code: str, tree: Path, job: dict, env: dict | None = None) -> dict:
    """Run the Python ``code`` in a child process with the package of ``tree`` (a git
    worktree) first on its path, ``job`` as JSON in ``argv[1]``; the JSON of its last
    line of output, which must name (``"package"``) a package inside ``tree`` (returned
    relative to ``tree``, so that no machine's path is recorded). ``env``: more
    environment variables of the child."""
    env = dict(os.environ, **(env or {}), PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", code, json.dumps(job)], env=env, cwd=tree,
                         capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"child in {tree} failed:\n{out.stderr[-3000:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    package = Path(result["package"]).resolve()
    if not package.is_relative_to(tree.resolve()):
        raise RuntimeError(f"child imported {result['package']}, not the package of {tree}")
    result["package"] = str(package.relative_to(tree.resolve()))
    return result


#: The prefix of the line in which a benchmark's child process prints its JSON result.
RESULT_TAG = "RESULT "


def run_child_module(module: str, flag: str, payload: Any) -> subprocess.CompletedProcess:
    """``python -m module flag JSON(payload)`` from the repository root, unbuffered, its
    output captured (the child prints its result with :data:`RESULT_TAG`)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", module, flag, json.dumps(payload)],
                          capture_output=True, text=True, env=env, cwd=ROOT)


def child_result(stdout: str) -> Any:
    """The JSON after :data:`RESULT_TAG` in a child's output."""
    line = next(x for x in stdout.splitlines() if x.startswith(RESULT_TAG))
    return json.loads(line[len(RESULT_TAG):])
