"""`shift-label stats`: DuckDB queries over one dataset directory's Parquet tables."""

from __future__ import annotations

from pathlib import Path

from pipeline.labelling.manifest import BuildError, read_dataset_manifest
from pipeline.labelling.schema import ARTIFACT_SCHEMA_VERSION


def _connect(ds_dir: Path):
    import duckdb

    if not (ds_dir / "manifest.json").is_file():
        found = sorted(p.parent.name for p in ds_dir.glob("ds-*/manifest.json")) if ds_dir.is_dir() else []
        hint = f" (it holds {', '.join(found)}: pass one of those)" if found else ""
        raise BuildError(f"--artifacts {ds_dir} is not a dataset directory (no manifest.json){hint}: pass the "
                         "OUT/ds-<hash> folder that `shift-label build` printed")
    manifest = read_dataset_manifest(ds_dir, "re-run `shift-label build` (its --out) to write it again")
    if manifest.get("schema_version") != ARTIFACT_SCHEMA_VERSION:
        raise BuildError(
            f"{ds_dir} has artifact schema {manifest.get('schema_version')}, this tool reads "
            f"{ARTIFACT_SCHEMA_VERSION}; re-run `shift-label build`"
        )
    con = duckdb.connect()
    labels_glob = str(ds_dir / "labels" / "**" / "*.parquet").replace("'", "''")
    samples = str(ds_dir / "samples.parquet").replace("'", "''")
    try:
        con.execute(f"CREATE VIEW labels AS SELECT * FROM read_parquet('{labels_glob}', hive_partitioning = true)")
        con.execute(f"CREATE VIEW samples AS SELECT * FROM read_parquet('{samples}')")
    except duckdb.Error as exc:
        raise BuildError(f"cannot read the Parquet tables of {ds_dir}: {_first_line(exc)}; re-run "
                         "`shift-label build` (its --out) to write them again") from None
    return con, manifest


def _first_line(exc: BaseException) -> str:
    """DuckDB's messages carry the SQL and a caret on further lines: the first line only."""
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _rows(con, sql: str) -> tuple[list[str], list[tuple]]:
    import duckdb

    try:
        cur = con.execute(sql)
    except duckdb.Error as exc:
        raise BuildError(f"query failed (corrupt or foreign Parquet?): {_first_line(exc)}; re-run "
                         "`shift-label build` (its --out) to write the tables again") from None
    return [d[0] for d in cur.description], cur.fetchall()


def _sql_text(value: str) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def _set_rows(manifest: dict) -> str:
    """UNION ALL clauses of the per-set rows of the informativeness table: one ``(set <name>)``
    row per split for every rule set of the manifest (:func:`pipeline.rulekit.rule_sets.group_rule_ids`
    wrote them, the known sets first)."""
    sets = manifest.get("rule_sets")
    if not isinstance(sets, dict):
        return ""
    out = []
    for name, ids in sets.items():
        if not isinstance(ids, list) or not ids:
            continue
        members = ", ".join(_sql_text(r) for r in ids)
        out.append(f"""
        UNION ALL
        SELECT {_sql_text(f"(set {name})")} AS rule, split, count(*) AS samples, round(avg((NOT ok)::INT), 4)
        FROM (SELECT split, sample_idx, bool_and(gt_ok) AS ok FROM g WHERE rule IN ({members})
              GROUP BY split, sample_idx)
        GROUP BY split""")
    return "".join(out)


def compute_stats(ds_dir: str | Path) -> dict[str, tuple[list[str], list[tuple]]]:
    """{table name: (column names, rows)}, four tables:

    - compliance: share of compliant anchors per rule x split x city;
    - activity: share of samples where the rule rules out at least one anchor, per rule x split;
    - informativeness: share of samples whose ground-truth anchor violates the rule (and the
      unified label, the AND over all rules, and each rule set's label, the AND over its rules:
      rows ``(set <name>)`` from the manifest's ``rule_sets``), per rule x split;
    - failures: the failed samples (failures.parquet) counted per stage x rule x error type.
    """
    ds_dir = Path(ds_dir)
    con, manifest = _connect(ds_dir)
    k = int(manifest["anchors"]["K"])  # checked by read_dataset_manifest
    out = {}
    out["compliance"] = _rows(
        con,
        f"""
        SELECT l.rule, l.split, s.city, count(*) AS samples,
               round(sum(l.n_compliant) / (count(*) * {k}.0), 4) AS compliant_anchor_rate
        FROM labels l JOIN samples s USING (sample_idx)
        GROUP BY ALL ORDER BY ALL
        """,
    )
    out["activity"] = _rows(
        con,
        """
        SELECT rule, split, count(*) AS samples, round(avg(active::INT), 4) AS active_rate
        FROM labels GROUP BY ALL ORDER BY ALL
        """,
    )
    out["informativeness"] = _rows(
        con,
        f"""
        WITH g AS (
            SELECT l.rule, l.split, l.sample_idx, l.compliant[s.gt_class + 1] AS gt_ok
            FROM labels l JOIN samples s USING (sample_idx)
        )
        SELECT rule, split, count(*) AS samples, round(avg((NOT gt_ok)::INT), 4) AS gt_violation_rate
        FROM g GROUP BY ALL
        UNION ALL
        SELECT '(unified)' AS rule, split, count(*) AS samples, round(avg((NOT ok)::INT), 4)
        FROM (SELECT split, sample_idx, bool_and(gt_ok) AS ok FROM g GROUP BY split, sample_idx)
        GROUP BY split
        {_set_rows(manifest)}
        ORDER BY 1, 2
        """,
    )
    fails = ds_dir / "failures.parquet"
    out["failures"] = _rows(
        con,
        f"SELECT stage, rule, error_type, count(*) AS n FROM read_parquet('{str(fails)}') GROUP BY ALL ORDER BY ALL",
    )
    return out
