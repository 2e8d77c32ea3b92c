"""DDP through torchrun on CPU (gloo, 2 processes): same code path as a GPU cluster."""

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch

from .helpers import TINY


@pytest.mark.slow
def test_torchrun_two_processes_sum_the_gp_precision(tmp_path):
    from tests.fixtures.tiny_artifacts import write_tiny_artifacts

    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    if torchrun is None:
        pytest.skip("torchrun not installed beside this python")
    art = write_tiny_artifacts(tmp_path / "ds", n=80)
    sets = [x for s in TINY if "threads" not in s for x in ("--set", s)]
    cmd = [torchrun, "--nproc_per_node", "2", "--master_port", "29561", "-m", "model.cli", "run",
           "-a", str(art), "-o", str(tmp_path / "run"), "-m", "sngp", "--no-evaluate",
           *sets, "--set", "run.device=cpu", "--set", "run.threads=1", "--set", "stage2.epochs=1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    best = torch.load(tmp_path / "run" / "stage2" / "best.pt", weights_only=False)
    # 48 train samples, 24 per rank, batches of 8: every sample's φφᵀ is in the precision once
    assert int(best["model"]["head.gp_layer.n_accumulated"]) == 48
    hist = json.loads((tmp_path / "run" / "stage2" / "metrics.json").read_text())["epochs"]
    assert len(hist) == 1 and "val_NLL" in hist[0]
