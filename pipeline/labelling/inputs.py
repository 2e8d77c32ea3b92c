"""Checks of a dataroot's files that the devkit would otherwise fail on with a traceback.

Cheap checks run before a build starts (the prediction split file, which is small); the
expensive ones (every table file) run only after the devkit has failed, to name the file that
made it fail. Each problem is one :class:`~pipeline.labelling.manifest.BuildError` line naming the
file, what is wrong and the fix.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.labelling.manifest import BuildError

_FIX_TABLES = "restore the nuScenes tables (re-download or re-extract them, or regenerate the world with `shift-label world`)"


def _read_json(path: Path, what: str):
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BuildError(f"{what} {path} is not UTF-8 text (byte {exc.start}); {_FIX_TABLES}") from None
    except OSError as exc:
        raise BuildError(f"{what} {path} cannot be read ({exc.strerror}); {_FIX_TABLES}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BuildError(f"{what} {path} is not valid JSON ({exc.msg} at line {exc.lineno}); {_FIX_TABLES}") from None


def check_prediction_split(dataroot: Path) -> None:
    """``maps/prediction/prediction_scenes.json`` must map scene names to lists of
    ``"<instance>_<sample>"`` tokens (the devkit's ``get_prediction_challenge_split`` input)."""
    path = dataroot / "maps" / "prediction" / "prediction_scenes.json"
    if not path.is_file():
        raise BuildError(f"{path} is missing: the prediction challenge split of the devkit; install it "
                         "under <dataroot>/maps/prediction/ (or regenerate the world with `shift-label world`)")
    data = _read_json(path, "prediction split file")
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and isinstance(v, list) and all(isinstance(t, str) and t.count("_") == 1 for t in v)
        for k, v in data.items()
    ):
        raise BuildError(f"prediction split file {path} has the wrong shape: expected an object mapping scene "
                         "names to lists of \"<instance>_<sample>\" tokens; restore the devkit's file")


def diagnose_tables(dataroot: Path, version: str, exc: BaseException) -> BuildError:
    """After the devkit failed to load ``version``: the first table file that is not a JSON list
    of records with a ``token``, or the devkit's own error when every file looks right."""
    for path in sorted((dataroot / version).glob("*.json")):
        data = _read_json(path, "table file")
        if not isinstance(data, list) or not all(isinstance(r, dict) and isinstance(r.get("token"), str) for r in data):
            return BuildError(f"table file {path} has the wrong shape: expected a JSON list of records that "
                              f"each have a \"token\"; {_FIX_TABLES}")
        if path.stem in REQUIRED_FIELDS:
            problem = _field_problem(path, data, path.stem)
            if problem is not None:
                return problem
    return BuildError(f"the devkit cannot load {version} from {dataroot}: {type(exc).__name__}: {exc}; {_FIX_TABLES}")


#: The fields of each table record that the build reads (beyond ``token``), with their JSON type;
#: every nuScenes v1.0 table has them.
REQUIRED_FIELDS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "scene": {"name": str, "first_sample_token": str, "log_token": str},
    "log": {"location": str},
    "sample": {"timestamp": int, "scene_token": str, "next": str, "prev": str},
    "sample_annotation": {"sample_token": str, "instance_token": str, "translation": list, "size": list,
                          "rotation": list, "next": str, "prev": str},
    "instance": {"category_token": str},
    "category": {"name": str},
}


def _field_problem(path: Path, records, table: str) -> BuildError | None:
    if not isinstance(records, list):
        return None
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            return None  # the shape check of diagnose_tables names it
        for name, kind in REQUIRED_FIELDS[table].items():
            if name not in rec:
                return BuildError(f"table file {path}: record {i} (token {rec.get('token')!r}) has no \"{name}\" "
                                  f"field, which every {table} record needs; {_FIX_TABLES}")
            if not isinstance(rec[name], kind) or isinstance(rec[name], bool):
                return BuildError(f"table file {path}: record {i} (token {rec.get('token')!r}) has a "
                                  f"\"{name}\" of type {type(rec[name]).__name__}, expected "
                                  f"{getattr(kind, '__name__', kind)}; {_FIX_TABLES}")
    return None


def check_table_fields(dataroot: Path, version: str, nusc) -> None:
    """The tables the devkit loaded (``nusc.<table>``) have the fields the build reads
    (:data:`REQUIRED_FIELDS`): a record without one is one BuildError naming the file and field."""
    for table in REQUIRED_FIELDS:
        problem = _field_problem(dataroot / version / f"{table}.json", getattr(nusc, table, None), table)
        if problem is not None:
            raise problem
