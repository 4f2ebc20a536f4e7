import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "scripts" / "numerics_matrix.py"

# Writes what the child process saw: PyTorch's kernel level, its thread pool and oneDNN's ISA cap.
PROBE = (
    "import json, os, sys, torch; json.dump({'capability': torch.backends.cpu.get_cpu_capability(), "
    "'threads': torch.get_num_threads(), 'onednn': os.environ.get('ONEDNN_MAX_CPU_ISA'), "
    "'seed': int(sys.argv[2])}, open(sys.argv[1] + '/results.json', 'w'))"
)


@pytest.mark.slow  # ~35 s; a developer tool, its settings test stays in make test
def test_matrix_runs_the_command_under_each_setting_and_collects_its_figures(tmp_path):
    out = tmp_path / "m"
    cmd = [sys.executable, str(SCRIPT), "--out", str(out), "--settings", "native,portable", "--seeds", "0,3"]
    cmd += ["--figure", "threads", "--figure", "capability", "--", sys.executable, "-c", PROBE, "{out}", "{seed}"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    doc = json.loads((out / "matrix.json").read_text())
    runs = {(r["setting"], r["seed"]): r for r in doc["runs"]}
    assert set(runs) == {(s, k) for s in ("native", "portable") for k in (0, 3)}
    assert all(r["rc"] == 0 for r in runs.values())
    for seed in (0, 3):
        assert runs[("portable", seed)]["capability"] == "DEFAULT"
        portable = json.loads((out / "portable" / f"seed{seed}" / "results.json").read_text())
        assert portable == {"capability": "DEFAULT", "threads": 1, "onednn": None, "seed": seed}
    assert runs[("native", 0)]["capability"] == doc["native"]
    assert doc["summary"]["threads"]["worst"] == 1 and doc["summary"]["threads"]["runs"] == 4
    assert "| portable | 3 | 0 |" in (out / "matrix.md").read_text()
    # Called again with one more seed, it runs only that seed's settings and keeps the recorded runs.
    first = (out / "native" / "seed0" / "results.json").stat().st_mtime_ns
    again = [a if a != "0,3" else "0,3,5" for a in cmd]
    subprocess.run(again, check=True, capture_output=True, text=True)
    doc = json.loads((out / "matrix.json").read_text())
    assert sorted(r["setting"] for r in doc["runs"] if r["seed"] == 5) == ["native", "portable"]
    assert len(doc["runs"]) == 6 and (out / "native" / "seed0" / "results.json").stat().st_mtime_ns == first


def test_matrix_lists_only_what_the_cpu_has_and_refuses_unknown_settings(tmp_path):
    listed = subprocess.run([sys.executable, str(SCRIPT), "--list"], check=True, capture_output=True, text=True)
    names = [line.split()[0] for line in listed.stdout.splitlines() if not line.startswith("native kernel")]
    native = listed.stdout.rsplit("native kernel level: ", 1)[1].strip()
    assert names[0] == "native" and "portable" in names and ("default" in names) == (native != "DEFAULT")
    assert ("avx512" in names) is False  # never listed: on an AVX-512 CPU it is native, elsewhere unavailable
    assert ("avx2" in names) == (native == "AVX512")
    bad = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path), "--settings", "fast", "--", "true"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "unknown setting" in bad.stderr
