"""Approvals are signatures the loader verifies: a checksum (hand re-hash) is not an approval,
an untrusted key is refused, shipped rules verify on a fresh machine with nothing but the
embedded maintainer key."""

from __future__ import annotations

import base64
import hashlib
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli.rules import app
from pipeline.rulekit import trust
from pipeline.rulekit.loader import (
    DEFAULT_RULES_DIR,
    RuleIntegrityError,
    dumps_toml,
    load_rules,
    read_meta,
    write_rule,
)

META = {"text": "Keep moving.", "rule_set": "stop",
        "provenance": {"source": "llm", "author": "t", "approved_by": "rev"}}
CODE = "import numpy as np\n\n\ndef check(ctx):\n    return ctx.all_compliant()\n"
REPO = Path(__file__).resolve().parents[3]


@pytest.fixture
def rules(tmp_path: Path) -> Path:
    d = tmp_path / "ws" / "rules"
    shutil.copytree(DEFAULT_RULES_DIR, d)
    return d


def rehash(rules: Path, rid: str) -> None:
    """What an attacker (or a hurried maintainer) does: edit the code, re-hash it by hand."""
    py, toml = rules / f"{rid}.py", rules / f"{rid}.toml"
    py.write_bytes(py.read_bytes() + b"\n# edited\n")
    meta = read_meta(toml)
    toml.write_text(toml.read_text().replace(meta["sha256"], hashlib.sha256(py.read_bytes()).hexdigest()))


def test_shipped_rules_verify_with_the_embedded_maintainer_key_alone(tmp_path: Path) -> None:
    """A fresh machine / CI: empty HOME, no SHIFT_KEYS_DIR. Run in a clean interpreter."""
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "SHIFT_KEYS_DIR"} | {"HOME": str(home)}
    code = ("from pipeline.rulekit.loader import load_rules\n"
            "from pipeline.rulekit import trust\n"
            "rs = load_rules()\n"
            "assert not trust.user_keys(), trust.user_keys()\n"
            "print(sorted(r.id for r in rs))\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['drivable_area', 'pedestrian_crossing', 'red_light', 'right_of_way']"
    assert not (home / ".config").exists()  # loading never creates keys


def test_shipped_rules_are_signed_by_the_maintainer_key(keys_dir: Path) -> None:
    assert not any(keys_dir.iterdir())
    maint = set(trust.MAINTAINER_KEYS)
    for toml in sorted(DEFAULT_RULES_DIR.glob("*.toml")):
        meta = read_meta(toml)
        assert meta["approval"]["key_id"] in maint, toml
        assert trust.verify_meta(meta, trust.trusted_keys()).origin.startswith("maintainer")
    assert len(load_rules(DEFAULT_RULES_DIR)) == 4


def test_hand_rehash_is_refused_with_the_pin_hint(rules: Path) -> None:
    rehash(rules, "red_light")
    with pytest.raises(RuleIntegrityError) as err:
        load_rules(rules)
    msg = str(err.value)
    assert "red_light.toml" in msg and "not an approval" in msg and "does not verify" in msg
    assert "shift-rules pin red_light --reviewer NAME" in msg and "git checkout rules/" in msg
    assert "\n" not in msg  # one line


def test_hand_rehash_without_the_approval_table_is_refused(rules: Path) -> None:
    rehash(rules, "red_light")
    toml = rules / "red_light.toml"
    meta = read_meta(toml)
    meta.pop("approval")
    toml.write_text(dumps_toml(meta))
    with pytest.raises(RuleIntegrityError, match="carries no approval signature"):
        load_rules(rules, select=["red_light"])


@pytest.mark.parametrize("field,value", [("text", "Anything goes."), ("rule_set", "drivability"),
                                         ("approved_by", "mallory"), ("id", None)])
def test_editing_any_signed_field_breaks_the_approval(rules: Path, field: str, value) -> None:
    toml = rules / "red_light.toml"
    meta = read_meta(toml)
    if field == "id":  # a rule re-labelled as another one: copy its files under a new name
        meta["id"] = "stop_all"
        (rules / "stop_all.py").write_bytes((rules / "red_light.py").read_bytes())
        (rules / "stop_all.toml").write_text(dumps_toml(meta))
        rid = "stop_all"
    else:
        (meta["provenance"] if field == "approved_by" else meta)[field] = value
        toml.write_text(dumps_toml(meta))
        rid = "red_light"
    with pytest.raises(RuleIntegrityError, match="does not verify"):
        load_rules(rules, select=[rid])


def test_signature_by_an_untrusted_key_is_refused(rules: Path, tmp_path: Path, keys_dir: Path) -> None:
    other = tmp_path / "mallory-keys"
    trust.create_signing_key(other)
    signer = trust.Signer(trust._load_private(other / "signing.key"), other / "signing.key")
    (rules / "red_light.py").write_bytes(b"import numpy as np\n\ndef check(ctx):\n    return ctx.all_compliant()\n")
    meta = read_meta(rules / "red_light.toml")
    write_rule(rules, "red_light", (rules / "red_light.py").read_bytes(),
               {"text": meta["text"], "rule_set": meta["rule_set"], "provenance": meta["provenance"]},
               signer=signer)
    with pytest.raises(RuleIntegrityError, match=f"signed by key '{signer.key_id}', which is not trusted"):
        load_rules(rules, select=["red_light"])
    # Trusting the key (a deliberate act, outside the workspace) makes it load.
    r = CliRunner().invoke(app, ["keys", "--trust", str(other / "signing.pub")])
    assert r.exit_code == 0, r.output
    assert (keys_dir / "trusted" / f"{signer.key_id}.pub").is_file()
    assert signer.key_id in r.output
    load_rules(rules, select=["red_light"])


def test_forged_signature_bytes_are_refused(rules: Path) -> None:
    toml = rules / "red_light.toml"
    meta = read_meta(toml)
    sig = bytearray(base64.b64decode(meta["approval"]["signature"]))
    sig[0] ^= 1
    meta["approval"]["signature"] = base64.b64encode(bytes(sig)).decode()
    toml.write_text(dumps_toml(meta))
    with pytest.raises(RuleIntegrityError, match="does not verify"):
        load_rules(rules, select=["red_light"])


def test_write_rule_signs_with_a_new_local_key_outside_the_workspace(tmp_path: Path,
                                                                     keys_dir: Path) -> None:
    rules = tmp_path / "ws" / "rules"
    write_rule(rules, "keep", CODE, META)
    key = keys_dir / "signing.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert stat.S_IMODE(keys_dir.stat().st_mode) == 0o700
    (rule,) = load_rules(rules)
    assert rule.id == "keep"
    # A second approval reuses the key (same key id).
    kid = read_meta(rules / "keep.toml")["approval"]["key_id"]
    write_rule(rules, "keep2", CODE, META)
    assert read_meta(rules / "keep2.toml")["approval"]["key_id"] == kid


def test_first_approval_announces_the_key_on_stderr(tmp_path: Path, keys_dir: Path, capfd) -> None:
    write_rule(tmp_path / "ws" / "rules", "keep", CODE, META)
    err = capfd.readouterr().err
    assert "created approval signing key" in err and str(keys_dir / "signing.key") in err


def test_keys_dir_inside_the_checkout_is_refused_and_not_trusted(tmp_path: Path, monkeypatch) -> None:
    repo = tmp_path / "repo"
    (repo / ".git").mkdir(parents=True)
    rules = repo / "rules"
    inside = repo / "keys"
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(inside))
    with pytest.raises(trust.TrustError, match="inside the workspace"):
        write_rule(rules, "keep", CODE, META)
    # A key planted inside the checkout vouches for nothing.
    trust.create_signing_key(inside)
    planted = trust.Signer(trust._load_private(inside / "signing.key"), inside / "signing.key")
    write_rule(rules, "keep", CODE, META, signer=planted)
    with pytest.raises(RuleIntegrityError, match="not trusted"):
        load_rules(rules)


def test_group_readable_private_key_is_refused(keys_dir: Path) -> None:
    trust.create_signing_key(keys_dir)
    os.chmod(keys_dir / "signing.key", 0o644)
    with pytest.raises(trust.TrustError, match="chmod 600"):
        trust.local_signer()


def test_message_binds_every_field() -> None:
    meta = {"id": "r", "sha256": "a" * 64, "rule_set": "stop", "text": "t",
            "provenance": {"source": "llm", "approved_by": "x", "approved_at": "2025-01-01T00:00:00Z"}}
    base = trust.approval_message(meta, "k1")
    assert base.startswith(trust.DOMAIN)
    assert trust.approval_message(meta, "k2") != base
    for key in ("id", "sha256", "rule_set", "text"):
        assert trust.approval_message({**meta, key: "z"}, "k1") != base
    for key in ("source", "approved_by", "approved_at"):
        assert trust.approval_message({**meta, "provenance": {**meta["provenance"], key: "z"}}, "k1") != base


def test_keys_command_shows_the_directory_and_trusted_keys(keys_dir: Path) -> None:
    r = CliRunner().invoke(app, ["keys"])
    assert r.exit_code == 0, r.output
    assert str(keys_dir) in r.output and "none yet" in r.output
    assert next(iter(trust.MAINTAINER_KEYS)) in r.output
    r = CliRunner().invoke(app, ["keys", "--init"])
    assert r.exit_code == 0 and (keys_dir / "signing.key").is_file()
    kid = trust.local_signer(create=False).key_id
    assert kid in CliRunner().invoke(app, ["keys"]).output
    bad = keys_dir.parent / "bad.pub"
    bad.write_text("ssh-rsa AAAA nope\n")
    r = CliRunner().invoke(app, ["keys", "--trust", str(bad)])
    assert r.exit_code == 2 and "expected a line" in r.output


def test_keys_the_rules_own_workspace_holds_are_not_trusted(tmp_path, monkeypatch):
    """A workspace without git: W/rules signed with a key kept in W/keys is refused (the key is
    as editable as the rules). Found by an independent attacker."""
    from pipeline.rulekit.loader import (
        DEFAULT_RULES_DIR,
        RuleIntegrityError,
        load_rules,
        write_rule,
    )

    ws = tmp_path / "ws"
    shutil.copytree(DEFAULT_RULES_DIR, ws / "rules")
    outside = tmp_path / "home-keys"
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(outside))
    code = (ws / "rules" / "red_light.py").read_bytes() + b"\n# edited\n"
    write_rule(ws / "rules", "red_light", code, {"text": "t", "rule_set": "stop",
               "provenance": {"source": "hand-written", "author": "a", "approved_by": "a"}})
    assert "red_light" in [r.id for r in load_rules(ws / "rules")]  # key outside: trusted
    shutil.move(str(outside), str(ws / "keys"))
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(ws / "keys"))
    with pytest.raises(RuleIntegrityError, match="red_light"):
        load_rules(ws / "rules")


def test_keys_others_can_change_are_not_trusted(tmp_path, monkeypatch):
    from pipeline.rulekit.loader import (
        DEFAULT_RULES_DIR,
        RuleIntegrityError,
        load_rules,
        write_rule,
    )

    keys = tmp_path / "keys"
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(keys))
    rules = tmp_path / "ws" / "rules"
    shutil.copytree(DEFAULT_RULES_DIR, rules)
    write_rule(rules, "red_light", (rules / "red_light.py").read_bytes() + b"\n# edited\n",
               {"text": "t", "rule_set": "stop",
                "provenance": {"source": "hand-written", "author": "a", "approved_by": "a"}})
    assert "red_light" in [r.id for r in load_rules(rules)]
    os.chmod(keys, 0o777)  # anyone could plant a key here now
    with pytest.raises(RuleIntegrityError, match="red_light"):
        load_rules(rules)


def test_a_deeply_nested_toml_is_one_integrity_error(tmp_path):
    from pipeline.rulekit.loader import DEFAULT_RULES_DIR, RuleIntegrityError, load_rules

    rules = tmp_path / "rules"
    shutil.copytree(DEFAULT_RULES_DIR, rules)
    toml = rules / "red_light.toml"
    toml.write_text(toml.read_text() + "x = " + "[" * 2000 + "]" * 2000 + "\n")
    with pytest.raises(RuleIntegrityError, match="not valid TOML"):
        load_rules(rules)


def test_keys_command_keeps_a_keys_dir_inside_the_checkout_out(tmp_path: Path, monkeypatch) -> None:
    """`keys` applies the loader's guard: a keys directory inside the checkout holding the
    workspace's rules/ gets no signing key from --init, and a key planted there is not listed as
    trusted (the loader ignores it), whether the workspace is the cwd or --workspace."""
    repo = tmp_path / "repo"
    (repo / ".git").mkdir(parents=True)
    (repo / "rules").mkdir()
    inside = repo / "keys"
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(inside))
    monkeypatch.delenv("SHIFT_WORKSPACE", raising=False)
    monkeypatch.chdir(repo)
    r = CliRunner().invoke(app, ["keys", "--init"])
    assert r.exit_code == 2 and "inside the workspace" in r.output, r.output
    assert not (inside / trust.SIGNING_KEY_NAME).exists()
    trust.create_signing_key(inside)
    planted = trust.key_id_of(trust._load_private(inside / trust.SIGNING_KEY_NAME).public_key())
    for args in ([], ["--workspace", str(repo)]):
        r = CliRunner().invoke(app, ["keys", *args])
        assert r.exit_code == 0, r.output
        assert planted not in r.output and "its keys are ignored" in r.output
        assert next(iter(trust.MAINTAINER_KEYS)) in r.output
    assert planted not in trust.trusted_keys(workspace=trust.guarded_root(repo / "rules"))  # what the loader sees
    other = trust.create_signing_key(tmp_path / "other").parent / trust.SIGNING_PUB_NAME
    r = CliRunner().invoke(app, ["keys", "--trust", str(other)])  # it would be ignored there too
    assert r.exit_code == 2 and "inside the workspace" in r.output and not (inside / "trusted").exists()
    # a directory with neither rules/ nor a checkout (a home directory) guards nothing
    home = tmp_path / "home"
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(home / ".config" / "shift" / "keys"))
    home.mkdir()
    monkeypatch.chdir(home)
    r = CliRunner().invoke(app, ["keys", "--init"])
    assert r.exit_code == 0 and (home / ".config" / "shift" / "keys" / trust.SIGNING_KEY_NAME).is_file(), r.output
