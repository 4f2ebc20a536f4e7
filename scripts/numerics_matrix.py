"""Run one command under each setting of the numerics matrix and collect its figures.

PyTorch's kernel level (``ATEN_CPU_CAPABILITY``), oneDNN's instruction set (``ONEDNN_MAX_CPU_ISA``) and
the thread count change the last bits of convolutions and reductions much as another CPU does, so a
result that holds under every setting here is one that should hold on a user's machine.

    python scripts/numerics_matrix.py --out runs/matrix/quick --seeds 0,1,2,3,4 \
        --figure conditions.trained.success_rate -- visuomotor demo --quick --seed {seed} --out {out}

``{out}`` is replaced by ``OUT/<setting>/seed<seed>`` and ``{seed}`` by the seed; each figure is a dotted
path into ``{out}/results.json`` (``--results NAME`` for another file). ``OUT/matrix.json`` and
``OUT/matrix.md`` hold every run's figures and each figure's worst (lowest, or highest with
``--lower-is-better``) and mean. ``--settings`` picks named settings (``--list`` shows them) and
A matrix that was stopped resumes: the runs ``OUT/matrix.json`` already holds for the same command are
kept (``--rerun`` runs them again). Without ``--figure`` the exit status is the figure (``make test``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

# Each setting: environment variables over the caller's. "native" is the machine as it comes.
SETTINGS: dict[str, dict[str, str]] = {
    "native": {},
    "default": {"ATEN_CPU_CAPABILITY": "default"},
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "avx512": {"ATEN_CPU_CAPABILITY": "avx512"},
    "threads1": {"OMP_NUM_THREADS": "1"},
    "onednn-sse41": {"ONEDNN_MAX_CPU_ISA": "SSE41"},
    "onednn-avx2": {"ONEDNN_MAX_CPU_ISA": "AVX2"},
    # PyTorch's portable kernels on one thread: what CI's second pass runs. (oneDNN capped at SSE4.1 on
    # top made the quick demo's encoder training 6x slower, past the test timeout.)
    "portable": {"ATEN_CPU_CAPABILITY": "default", "OMP_NUM_THREADS": "1"},
}
ISA_ORDER = ("DEFAULT", "AVX2", "AVX512")


def _clean_environment() -> dict[str, str]:
    """The caller's environment without the variables the settings set: ``native`` is the machine as
    it comes even when the matrix itself runs under a setting (CI's second pass)."""
    names = {k for env in SETTINGS.values() for k in env}
    return {k: v for k, v in os.environ.items() if k not in names}


def native_capability() -> str:
    """PyTorch's kernel level on this CPU when nothing limits it (``DEFAULT``, ``AVX2`` or ``AVX512``)."""
    env = _clean_environment()
    code = "import torch; print(torch.backends.cpu.get_cpu_capability())"
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()


def available_settings(native: str) -> list[str]:
    """The settings this CPU can run: a kernel level or oneDNN ISA above the native one is left out."""
    level = ISA_ORDER.index(native) if native in ISA_ORDER else 0
    names = []
    for name, env in SETTINGS.items():
        isa = env.get("ATEN_CPU_CAPABILITY", "").upper()
        onednn = env.get("ONEDNN_MAX_CPU_ISA", "").upper()
        if isa in ISA_ORDER and ISA_ORDER.index(isa) > level:
            continue
        if onednn == "AVX2" and level < 1:
            continue
        if isa and ISA_ORDER.index(isa) == level and name != "portable":
            continue  # the same kernels as native
        names.append(name)
    return names


def dotted(doc: Any, path: str) -> Any:
    for part in path.split("."):
        doc = doc[int(part)] if isinstance(doc, list) else doc[part]
    return doc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/matrix", help="folder of the runs and the summary")
    p.add_argument("--settings", help="comma-separated setting names (default: every one this CPU has)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds for {seed}")
    p.add_argument("--figure", action="append", default=[], help="dotted path into the results file (repeat)")
    p.add_argument("--results", default="results.json", help="the results file inside {out}")
    p.add_argument("--lower-is-better", action="store_true", help="the worst figure is the highest")
    p.add_argument("--list", action="store_true", help="list the settings and exit")
    p.add_argument("--rerun", action="store_true", help="run again what an earlier call of this command recorded")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND with {out} and {seed}")
    args = p.parse_args(argv)
    native = native_capability()
    names = available_settings(native)
    if args.list:
        for n in names:
            print(f"{n:14s} {' '.join(f'{k}={v}' for k, v in SETTINGS[n].items()) or '(as the machine comes)'}")
        print(f"native kernel level: {native}")
        return 0
    if args.settings:
        names = [s.strip() for s in args.settings.split(",")]
        unknown = [s for s in names if s not in SETTINGS]
        if unknown:
            p.error(f"unknown setting(s) {unknown}; --list shows them")
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("give the command after --")
    seeds = [int(s) for s in args.seeds.split(",")]
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    # A matrix that was stopped goes on where it was: runs already recorded for this command are kept.
    runs: list[dict[str, Any]] = []
    previous = root / "matrix.json"
    if previous.is_file() and not args.rerun:
        doc = json.loads(previous.read_text())
        if doc.get("command") == command:
            runs = [r for r in doc["runs"] if r["rc"] == 0]
    done = {(r["setting"], r["seed"]) for r in runs}
    for seed in seeds:  # seeds outermost: a matrix stopped early has every setting of its first seeds
        for name in names:
            if (name, seed) in done:
                continue
            out = root / name / f"seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            argv_run = [a.replace("{out}", str(out)).replace("{seed}", str(seed)) for a in command]
            env = {**_clean_environment(), **SETTINGS[name]}
            t0 = time.perf_counter()
            with open(out / "matrix_log.txt", "w") as log:
                rc = subprocess.run(argv_run, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
            row: dict[str, Any] = {"setting": name, "seed": seed, "rc": rc, "seconds": time.perf_counter() - t0}
            results = out / args.results
            for fig in args.figure:
                try:
                    row[fig] = dotted(json.loads(results.read_text()), fig)
                except (OSError, KeyError, IndexError, ValueError) as exc:
                    row[fig] = None
                    row.setdefault("errors", []).append(f"{fig}: {exc!r}")
            runs.append(row)
            print(json.dumps(row), flush=True)
            _write_summary(root, native, runs, args.figure, args.lower_is_better, command)
    return 0 if all(r["rc"] == 0 for r in runs) else 1


def _write_summary(
    root: Path, native: str, runs: list[dict[str, Any]], figures: list[str], lower: bool, command: list[str]
) -> None:
    summary: dict[str, Any] = {}
    for fig in figures:
        values = [r[fig] for r in runs if isinstance(r.get(fig), int | float)]
        if values:
            worst = max(values) if lower else min(values)
            summary[fig] = {"worst": worst, "mean": sum(values) / len(values), "runs": len(values)}
    doc = {"command": command, "native": native, "cpu": _cpu_model(), "runs": runs, "summary": summary}
    tmp = root / "matrix.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2))
    tmp.replace(root / "matrix.json")
    cols = ["setting", "seed", "rc", *figures]
    lines = [
        f"`{' '.join(command)}` on {doc['cpu']} (native kernels {native})",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + " --- |" * len(cols),
    ]
    lines += ["| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |" for r in runs]
    lines += ["", "| figure | worst | mean | runs |", "| --- | --- | --- | --- |"]
    lines += [f"| {f} | {_fmt(s['worst'])} | {_fmt(s['mean'])} | {s['runs']} |" for f, s in summary.items()]
    tmp = root / "matrix.md.tmp"
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(root / "matrix.md")


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


if __name__ == "__main__":
    sys.exit(main())
