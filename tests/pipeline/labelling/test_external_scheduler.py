"""`--scheduler`: a build on an external Dask scheduler labels exactly as the serial build, with
the rules run confined inside that cluster's workers."""

from __future__ import annotations

import pyarrow.dataset as pads

from pipeline.labelling.job import BuildConfig, build


def _labels(ds) -> dict:
    t = pads.dataset(ds / "labels", format="parquet", partitioning="hive").to_table()
    return {(r["rule"], r["sample_idx"]): tuple(r["compliant"]) for r in t.to_pylist()}


def test_external_scheduler_labels_like_the_serial_build(mini_world, tmp_path):
    from dask.distributed import Client, LocalCluster

    common = dict(dataroot=str(mini_world), version="v1.0-mini", raster="test", limit=16, anchors_k=4,
                  chunk_size=8, quiet=True)
    serial = build(BuildConfig(out=str(tmp_path / "serial"), workers=0, **common))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        external = build(BuildConfig(out=str(tmp_path / "external"), scheduler=cluster.scheduler_address, **common))

        def layers():  # on the worker: the confined rule processes its build left warm
            from pipeline.labelling import job

            return [p.layers for state in job._WORKER_STATE.values() for ex in state["rules"].values()
                    for p in ex.procs.values()]

        worker_layers = next(iter(client.run(layers).values()))
    assert external.dataset_dir.name == serial.dataset_dir.name
    assert _labels(external.dataset_dir) == _labels(serial.dataset_dir)
    assert worker_layers and all("seccomp" in la and any(x.startswith("landlock") for x in la) for la in worker_layers)


def test_scheduler_file_labels_like_the_serial_build(mini_world, tmp_path):
    """`--scheduler-file F` (the JSON `dask scheduler --scheduler-file F` writes) reaches the same
    cluster as its address; both together, or a missing file, are one refusal before anything runs."""
    import pytest
    from dask.distributed import Client, LocalCluster

    from pipeline.labelling.manifest import BuildError

    common = dict(dataroot=str(mini_world), version="v1.0-mini", raster="test", limit=8, anchors_k=4,
                  chunk_size=8, quiet=True)
    serial = build(BuildConfig(out=str(tmp_path / "serial"), workers=0, **common))
    sched_file = tmp_path / "scheduler.json"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        client.write_scheduler_file(str(sched_file))
        external = build(BuildConfig(out=str(tmp_path / "external"), scheduler_file=str(sched_file), **common))
        with pytest.raises(BuildError, match="together"):
            build(BuildConfig(out=str(tmp_path / "both"), scheduler=cluster.scheduler_address,
                              scheduler_file=str(sched_file), **common))
    assert _labels(external.dataset_dir) == _labels(serial.dataset_dir)
    with pytest.raises(BuildError, match="no such file"):
        build(BuildConfig(out=str(tmp_path / "missing"), scheduler_file=str(tmp_path / "nope.json"), **common))
    assert not (tmp_path / "both").exists() or not any((tmp_path / "both").glob("ds-*"))
