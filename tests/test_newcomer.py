"""A newcomer's whole path, as a shell script would run it: from a directory outside the checkout,
with the console scripts only, stdout captured as `$(...)` would capture it (progress and logs
go to stderr): world -> build -> train (smoke preset) -> evaluate -> export -> devkit-eval ->
the Python predictor API."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def _sh(*args: str, cwd: Path, raw: bool = False) -> str:
    """Run a console script like a shell does; its stdout, stripped unless ``raw`` (stderr is free
    to chatter)."""
    env = {**os.environ, "COLUMNS": "100"}
    out = subprocess.run([str(BIN / args[0]), *args[1:]], cwd=cwd, capture_output=True, text=True,
                         timeout=600, env=env)
    assert out.returncode == 0, f"{' '.join(args)} exited {out.returncode}:\n{out.stderr[-3000:]}"
    return out.stdout if raw else out.stdout.strip()


def test_world_build_train_evaluate_export_score_predict(tmp_path):
    home = tmp_path / "newcomer"  # nothing of the checkout here: no rules/, no presets, no data/
    home.mkdir()
    old_umask = os.umask(0o022)
    try:
        world = _sh("shift-label", "world", "--preset", "mini", "--out", "world", "--quiet", cwd=home)
        assert world.startswith("wrote ") and (home / "world" / "v1.0-mini").is_dir()

        # with its progress bars on (they go to stderr): stdout is the dataset directory, one line
        ds = _sh("shift-label", "build", "--dataroot", "world", "--version", "v1.0-mini", "--out", "art",
                 "--workers", "0", "--limit", "24", "--anchors-k", "16", "--raster", "test", cwd=home, raw=True)
        assert ds.count("\n") == 1 and ds.endswith("\n") and not ds.startswith("\n"), repr(ds)
        ds = ds.strip()
        ds_dir = home / ds
        assert (ds_dir / "manifest.json").is_file(), ds
        assert {r["id"] for r in json.loads((ds_dir / "manifest.json").read_text())["rules"]} >= {"drivable_area"}

        config = _sh("shift-train", "run", "-a", str(ds_dir), "-o", "run", "--preset", "smoke", "--print-config",
                     cwd=home)
        assert "[model]" in config and 'backbone = "tiny"' in config and not (home / "run").exists()

        trained = _sh("shift-train", "run", "-a", str(ds_dir), "-o", "run", "--preset", "smoke", "--no-evaluate",
                      cwd=home, raw=True)
        assert trained == "", repr(trained)  # progress and the summary line are on stderr
        stats = json.loads(_sh("shift-label", "stats", "--artifacts", str(ds_dir), "--json", cwd=home))
        assert {"compliance", "activity", "informativeness", "failures"} <= set(stats)

        metrics = json.loads(_sh("shift-train", "evaluate", "run", "--json", cwd=home))  # stdout: JSON only
        assert metrics == json.loads((home / "run" / "eval" / "metrics.json").read_text())
        assert metrics["n_samples"] > 0

        # files written for teammates: readable by group/others as the umask (022) allows
        for f in ("run/config.json", "run/stage2/best.pt", "run/eval/metrics.json"):
            mode = stat.S_IMODE((home / f).stat().st_mode)
            assert mode & 0o044 == 0o044, (f, oct(mode))

        exported = _sh("shift-train", "export", "run", "--top-k", "5", "--quiet", cwd=home)
        assert Path(home / exported).is_file() or Path(exported).is_file(), exported
        scored = json.loads(_sh("shift-label", "devkit-eval", "--predictions", exported, "--dataroot", "world",
                                "--version", "v1.0-mini", "--no-offroad", "--json", cwd=home))
        assert abs(scored["MinADEK@1"] - metrics["minADE_1"]) < 1e-4

        code = ("import json, sys; from model import load_predictor; p = load_predictor('run'); "
                "ds = p.dataset('test'); r = p.predict_dataset(ds, [0, 1], seed=0); "
                "print(json.dumps({'shape': list(r.trajectories_global.shape), 'sum': float(r.probs.sum()), "
                "'K': p.num_anchors}))")
        got = json.loads(subprocess.run([sys.executable, "-c", code], cwd=home, capture_output=True, text=True,
                                        check=True, timeout=300).stdout)
        assert got["shape"] == [2, 5, 12, 2] and abs(got["sum"] - 2.0) < 1e-4 and got["K"] == 16
    finally:
        os.umask(old_umask)
