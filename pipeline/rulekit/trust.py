"""Rule approvals: Ed25519 signatures that the loader can tell apart from a file edit.

A content hash alone is a checksum: whoever edits ``rules/<id>.py`` can re-hash it into the
``.toml``. An *approval* is a signature over the rule's identity, content hash and meaning,
made by ``shift-rules review --approve`` / ``shift-rules pin`` with a private key that lives
**outside the workspace**; :func:`pipeline.rulekit.loader.load_rule` refuses any rule whose
``[approval]`` does not verify under a trusted public key.

Signed message (:func:`approval_message`): ``b"shift-rule-approval-v1\\n"`` followed by the
canonical JSON (sorted keys, ASCII, no spaces) of the fields :data:`SIGNED_FIELDS`::

    id, sha256 (of the .py bytes), rule_set, text, source, approved_by, approved_at, key_id

all taken from the ``.toml`` itself (top level and ``[provenance]``), so what is verified is
exactly what the loader hands out. The ``.toml`` records::

    [approval]
    scheme = "ed25519-v1"
    key_id = "<16 hex: sha256 of the raw public key>"
    signed = ["id", "sha256", ...]          # for readers; the verifier uses its own list
    signature = "<base64 Ed25519 signature>"

Keys:
    * private signing key: ``$SHIFT_KEYS_DIR/signing.key`` (default ``~/.config/shift/keys``;
      directory 0700, key 0600; created on the first approval, announced on stderr). A keys
      directory inside the checkout of the rules it would vouch for (the git work tree holding
      ``rules/``, see :func:`guarded_root`) is refused for signing and ignored for trust.
    * trusted public keys: the project's maintainer key(s) embedded below (shipped rules verify
      on a fresh machine or CI with nothing else), the public half of the local signing key,
      and every ``*.pub`` in the keys directory and its ``trusted/`` subdirectory
      (``shift-rules keys --trust FILE.pub`` adds one).

Public key files are one line ``ed25519 <base64 raw 32-byte key> [comment]``; PEM
``SubjectPublicKeyInfo`` files are accepted too.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import stat
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from pipeline.atomic import atomic_write_bytes

SCHEME = "ed25519-v1"
DOMAIN = b"shift-rule-approval-v1\n"
SIGNED_FIELDS: tuple[str, ...] = ("id", "sha256", "rule_set", "text", "source", "approved_by",
                                  "approved_at", "key_id")
SIGNING_KEY_NAME = "signing.key"
SIGNING_PUB_NAME = "signing.pub"

#: The project's maintainer public keys (``key_id -> base64 raw Ed25519 key``): the shipped
#: rules in ``rules/`` are signed with the matching private key, which is kept off the
#: repository. Embedded (not a data file) so every install, editable or not, trusts them.
MAINTAINER_KEYS: dict[str, str] = {
    "3783448e86b2f117": "rJf6yyLYNULPFSzkA3L46oQ2Vr+AQNlXPBVhOekVelI=",  # shift maintainers
}


class TrustError(RuntimeError):
    """An approval cannot be made or does not verify (the message says why and the fix)."""


# ------------------------------------------------------------------------------------- keys


def keys_dir() -> Path:
    """``$SHIFT_KEYS_DIR``, else ``~/.config/shift/keys``."""
    env = os.environ.get("SHIFT_KEYS_DIR")
    return Path(env).expanduser() if env else Path.home() / ".config" / "shift" / "keys"


def raw_public(pub: Ed25519PublicKey) -> bytes:
    return pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def key_id_of(pub: Ed25519PublicKey) -> str:
    return hashlib.sha256(raw_public(pub)).hexdigest()[:16]


def format_public(pub: Ed25519PublicKey, comment: str = "") -> str:
    line = f"ed25519 {base64.b64encode(raw_public(pub)).decode('ascii')}"
    return f"{line} {comment}".rstrip() + "\n"


def parse_public(text: str | bytes, where: str = "public key") -> Ed25519PublicKey:
    """A public key from our one-line format or PEM; raises TrustError naming ``where``."""
    data = text.encode("utf-8") if isinstance(text, str) else bytes(text)
    try:
        if data.lstrip().startswith(b"-----BEGIN"):
            pub = serialization.load_pem_public_key(data)
            if not isinstance(pub, Ed25519PublicKey):
                raise TrustError(f"{where}: not an Ed25519 public key")
            return pub
        parts = data.decode("ascii").split()
        if len(parts) < 2 or parts[0] != "ed25519":
            raise TrustError(f"{where}: expected a line `ed25519 <base64 key> [comment]`")
        raw = base64.b64decode(parts[1], validate=True)
        if len(raw) != 32:
            raise TrustError(f"{where}: an Ed25519 public key has 32 bytes, got {len(raw)}")
        return Ed25519PublicKey.from_public_bytes(raw)
    except TrustError:
        raise
    except (ValueError, UnicodeDecodeError, binascii.Error) as exc:
        raise TrustError(f"{where}: not a readable public key ({exc})") from exc


@dataclass(frozen=True)
class TrustedKey:
    key_id: str
    public: Ed25519PublicKey
    origin: str  # "maintainer (embedded)" or the file it came from


def maintainer_keys() -> list[TrustedKey]:
    out = []
    for kid, b64 in MAINTAINER_KEYS.items():
        pub = Ed25519PublicKey.from_public_bytes(base64.b64decode(b64))
        if key_id_of(pub) != kid:  # a typo in the table must not silently trust another key
            raise TrustError(f"embedded maintainer key {kid} does not match its id")
        out.append(TrustedKey(kid, pub, "maintainer (embedded in pipeline/rulekit/trust.py)"))
    return out


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except ValueError:
        return False


def guarded_root(rules_dir: Path) -> Path:
    """The tree a keys directory must stay out of for ``rules_dir``: the git work tree that
    holds it (the repository / workspace checkout), else the workspace whose ``rules/`` it is
    (its parent directory), else ``rules_dir`` itself: a key there is as editable as the rules
    it would vouch for."""
    d = Path(rules_dir).resolve()
    for parent in (d, *d.parents):
        if (parent / ".git").exists():
            return parent
    return d.parent if d.name == "rules" else d


def check_outside_workspace(directory: Path, workspace: Path | None) -> None:
    """Refuse a keys directory inside ``workspace`` (where rule files and candidates live: a
    key there is as editable as the rules it would vouch for)."""
    if workspace is not None and _inside(directory, workspace):
        raise TrustError(
            f"the keys directory {directory} is inside the workspace {workspace}; approval keys "
            "must live outside it: set SHIFT_KEYS_DIR to a directory elsewhere (default "
            "~/.config/shift/keys)")


def _private_to_user(path: Path) -> bool:
    """True when only this user (or root) can change ``path``: owned by us or root, not
    writable by group or others, not a symlink (like ssh's checks of authorized_keys)."""
    try:
        st = path.lstat()
    except OSError:
        return False
    if stat.S_ISLNK(st.st_mode) or st.st_uid not in (os.geteuid(), 0):
        return False
    return not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


def user_keys(directory: Path | None = None) -> list[TrustedKey]:
    """Public keys the local user trusts: the signing key's own, ``*.pub`` and ``trusted/*.pub``.
    A key file, or a directory holding it, that another user could change is not trusted."""
    d = Path(directory) if directory is not None else keys_dir()
    out: dict[str, TrustedKey] = {}
    if not _private_to_user(d):
        return []
    priv = d / SIGNING_KEY_NAME
    if priv.is_file():
        try:
            pub = _load_private(priv).public_key()
            out[key_id_of(pub)] = TrustedKey(key_id_of(pub), pub, str(priv))
        except TrustError:
            pass  # an unreadable signing key is reported when someone signs with it
    trusted_dir = d / "trusted"
    pubs = [*d.glob("*.pub"), *(trusted_dir.glob("*.pub") if _private_to_user(trusted_dir) else [])]
    for f in sorted(pubs):
        if not _private_to_user(f):
            continue
        try:
            pub = parse_public(f.read_bytes(), str(f))
        except (TrustError, OSError):
            continue
        out.setdefault(key_id_of(pub), TrustedKey(key_id_of(pub), pub, str(f)))
    return list(out.values())


def trusted_keys(workspace: Path | None = None) -> dict[str, TrustedKey]:
    """Every key whose approvals the loader accepts: maintainer keys, then the user's (user keys
    inside ``workspace`` are ignored, see :func:`check_outside_workspace`)."""
    keys = {k.key_id: k for k in maintainer_keys()}
    d = keys_dir()
    if d.is_dir() and not (workspace is not None and _inside(d, workspace)):
        for k in user_keys(d):
            keys.setdefault(k.key_id, k)
    return keys


def _load_private(path: Path) -> Ed25519PrivateKey:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TrustError(f"signing key {path} is readable by others (mode {stat.S_IMODE(mode):o}); "
                         f"restrict it: chmod 600 {path}")
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise TrustError(f"signing key {path} is not a readable unencrypted PEM key ({exc})") from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise TrustError(f"signing key {path} is not an Ed25519 key")
    return key


def create_signing_key(directory: Path, comment: str = "") -> Path:
    """Generate ``directory/signing.key`` (0600) and ``signing.pub``; the directory is 0700."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(directory, 0o700)
    path = directory / SIGNING_KEY_NAME
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # never clobber a key
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(pem)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException:  # Ctrl-C, disk full: no half-written key left to be taken as one
        path.unlink(missing_ok=True)
        raise
    atomic_write_bytes(directory / SIGNING_PUB_NAME,
                       format_public(key.public_key(), comment).encode("utf-8"))
    return path


@dataclass(frozen=True)
class Signer:
    key: Ed25519PrivateKey
    path: Path

    @property
    def key_id(self) -> str:
        return key_id_of(self.key.public_key())

    def sign(self, message: bytes) -> bytes:
        return self.key.sign(message)


def local_signer(workspace: Path | None = None, *, create: bool = True) -> Signer:
    """The local approval key (``keys_dir()/signing.key``), generated on first use with one
    line on stderr saying where. Raises TrustError if it is unusable or inside ``workspace``."""
    d = keys_dir()
    check_outside_workspace(d, workspace)
    path = d / SIGNING_KEY_NAME
    if not path.is_file():
        if not create:
            raise TrustError(f"no signing key at {path}; create one with `shift-rules keys --init`")
        import getpass

        try:
            who = getpass.getuser()
        except (KeyError, OSError):
            who = "unknown"
        create_signing_key(d, comment=f"{who} shift-rules approvals")
        signer = Signer(_load_private(path), path)
        print(f"shift-rules: created approval signing key {signer.key_id} at {path} (private: "
              f"keep it there; give {d / SIGNING_PUB_NAME} to others who should trust your "
              "approvals)", file=sys.stderr)
        return signer
    return Signer(_load_private(path), path)


# --------------------------------------------------------------------------------- approvals


def signed_values(meta: Mapping, key_id: str) -> dict[str, str]:
    """The values an approval binds, read from rule metadata (top level + ``provenance``)."""
    prov = meta.get("provenance") or {}
    vals = {
        "id": meta.get("id"), "sha256": meta.get("sha256"), "rule_set": meta.get("rule_set"),
        "text": meta.get("text"), "source": prov.get("source"),
        "approved_by": prov.get("approved_by"), "approved_at": prov.get("approved_at"),
        "key_id": key_id,
    }
    bad = [k for k, v in vals.items() if not isinstance(v, str) or not v]
    if bad:
        raise TrustError(f"approval fields missing or not strings: {bad}")
    return vals


def approval_message(meta: Mapping, key_id: str) -> bytes:
    vals = signed_values(meta, key_id)
    return DOMAIN + json.dumps(vals, sort_keys=True, ensure_ascii=True,
                               separators=(",", ":")).encode("ascii")


def sign_meta(meta: Mapping, signer: Signer) -> dict:
    """The ``[approval]`` table for ``meta`` (which must already hold id, sha256, ...)."""
    sig = signer.sign(approval_message(meta, signer.key_id))
    return {"scheme": SCHEME, "key_id": signer.key_id, "signed": list(SIGNED_FIELDS),
            "signature": base64.b64encode(sig).decode("ascii")}


def verify_meta(meta: Mapping, keys: Mapping[str, TrustedKey]) -> TrustedKey:
    """The trusted key that signed ``meta``'s approval; TrustError (the reason) otherwise."""
    appr = meta.get("approval")
    if not isinstance(appr, Mapping):
        raise TrustError("it carries no approval signature ([approval] table), so it was not "
                         "approved by shift-rules (a hand edit or re-hash, or an old-format file)")
    if appr.get("scheme") != SCHEME:
        raise TrustError(f"unknown approval scheme {appr.get('scheme')!r} (expected {SCHEME!r})")
    if list(appr.get("signed") or []) != list(SIGNED_FIELDS):
        raise TrustError(f"[approval].signed must list {list(SIGNED_FIELDS)}")
    kid = appr.get("key_id")
    if not isinstance(kid, str) or kid not in keys:
        raise TrustError(f"it is signed by key {kid!r}, which is not trusted here (trusted: "
                         f"{sorted(keys)}; see `shift-rules keys`)")
    try:
        sig = base64.b64decode(str(appr.get("signature", "")), validate=True)
        keys[kid].public.verify(sig, approval_message(meta, kid))
    except (InvalidSignature, binascii.Error, ValueError) as exc:
        raise TrustError(f"its approval signature by key {kid} does not verify: the rule or "
                         "its metadata was changed after approval") from exc
    return keys[kid]
