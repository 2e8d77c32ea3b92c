"""Static checks of LLM-generated rule code, before anything runs.

The code must be a small module of the rule shape (``pipeline.rulekit.api``):

* it parses, and is at most ``MAX_CODE_CHARS`` long;
* top level holds only a docstring, imports, constant assignments and function definitions;
* exactly one public function, ``check(ctx)`` with one positional parameter; any helpers are
  private (``_name``); no classes, decorators, ``async``, ``global``/``nonlocal``, generators;
* imports only from the allow-list (numpy, shapely, math, the rule-kit API, geometry and
  signals helpers);
* no file, process, network or introspection access: no dangerous builtins (``open``, ``eval``,
  ``exec``, ``compile``, ``__import__``, ``globals``, ``vars``, ``getattr`` with a computed or
  private name, ...), no dunder or private attribute access (``__subclasses__``, ``__globals__``,
  ``np._core``), no dunder strings (format-string tricks), no numpy file I/O (``np.load``,
  ``tofile``, ``memmap``, ``ctypeslib``);
* it does not assign to ``ctx`` or its attributes, and has no ``while True`` without ``break``.

This is the first of two layers: the sandbox (``sandbox.py``) contains whatever slips past.
"""

from __future__ import annotations

import ast
import re
from dataclasses import asdict, dataclass

MAX_CODE_CHARS = 20_000

ALLOWED_IMPORTS: tuple[str, ...] = (
    "numpy", "shapely", "math", "pipeline.rulekit.api", "pipeline.rulekit.geometry",
    "pipeline.rulekit.signals",
)
FORBIDDEN_NAMES: dict[str, str] = {
    "open": "file access", "exec": "dynamic code", "eval": "dynamic code",
    "compile": "dynamic code", "__import__": "import trick", "globals": "introspection",
    "locals": "introspection", "vars": "introspection", "dir": "introspection",
    "setattr": "attribute tampering", "delattr": "attribute tampering",
    "input": "interactive input", "breakpoint": "debugger", "help": "interactive help",
    "exit": "process exit", "quit": "process exit", "memoryview": "raw memory",
    "classmethod": "class machinery", "staticmethod": "class machinery", "super": "class machinery",
    "object": "class machinery (__subclasses__ walks)",
    "__builtins__": "builtins access", "__loader__": "import machinery", "__spec__": "import machinery",
    "os": "os module", "sys": "sys module", "subprocess": "processes", "socket": "network",
    "importlib": "import machinery", "builtins": "builtins module", "shutil": "file access",
    "pathlib": "file access", "io": "file access", "ctypes": "raw memory", "pickle": "code loading",
    "marshal": "code loading", "signal": "process control", "threading": "threads",
    "multiprocessing": "processes", "gc": "introspection", "inspect": "introspection",
}
#: numpy / shapely attributes that read or write files, or reach native code loading.
FORBIDDEN_ATTRS: dict[str, str] = {
    **{a: "numpy file I/O" for a in (
        "load", "save", "savez", "savez_compressed", "savetxt", "loadtxt", "genfromtxt",
        "fromfile", "tofile", "memmap", "fromregex", "DataSource", "open_memmap", "dump",
        "npyio", "recfromcsv", "recfromtxt")},
    **{a: "native code / build tools" for a in ("ctypeslib", "ctypes", "f2py", "distutils",
                                                 "testing", "lib_ext", "_core")},
    "system": "process", "popen": "process", "spawn": "process", "fork": "process",
    "exec_module": "import machinery", "load_module": "import machinery",
    "f_globals": "frame introspection", "f_locals": "frame introspection",
    "f_back": "frame introspection", "gi_frame": "frame introspection",
    "tb_frame": "frame introspection", "cr_frame": "frame introspection",
    "func_globals": "introspection",
    "compat": "numpy compat (reaches pickle/os)", "import_module": "import machinery",
    "modules": "sys.modules", "builtins": "builtins module",
    # Module names reached as attributes (np.lib.npyio.os, loader.importlib, ...).
    **{m: "module reached through an attribute" for m in (
        "os", "sys", "subprocess", "socket", "importlib", "pickle", "marshal", "shutil",
        "pathlib", "io", "signal", "threading", "multiprocessing", "gc", "inspect", "tempfile",
        "resource", "urllib", "http", "requests", "httpx", "ollama", "chromadb")},
}
_DUNDER_STR = re.compile(r"__\w+__")


@dataclass(frozen=True)
class Finding:
    """One problem in the code. ``severity`` is ``error`` (rejects) or ``warning``."""

    code: str  # short id, e.g. "forbidden-import"
    message: str
    line: int = 0
    col: int = 0
    severity: str = "error"

    def __str__(self) -> str:
        where = f"line {self.line}: " if self.line else ""
        return f"{where}[{self.code}] {self.message}"

    def to_dict(self) -> dict:
        return asdict(self)


def _allowed_module(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in ALLOWED_IMPORTS)


class _Checker(ast.NodeVisitor):
    def __init__(self) -> None:
        self.findings: list[Finding] = []
        self.ctx_names: set[str] = set()

    def add(self, node: ast.AST | None, code: str, msg: str, severity: str = "error") -> None:
        self.findings.append(Finding(code, msg, getattr(node, "lineno", 0),
                                     getattr(node, "col_offset", 0), severity))

    # -- imports
    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            if not _allowed_module(a.name):
                self.add(node, "forbidden-import",
                         f"import of {a.name!r}; allowed: {', '.join(ALLOWED_IMPORTS)}")
            elif a.name.startswith("pipeline") and a.asname is None:
                # 'import pipeline.rulekit.api' binds the whole 'pipeline' package.
                self.add(node, "forbidden-import",
                         f"write 'from {a.name} import ...' (a bare import binds all of 'pipeline')")

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        mod = node.module or ""
        if node.level:
            self.add(node, "forbidden-import", "relative import")
        elif not _allowed_module(mod) and not (node.names and all(
                _allowed_module(f"{mod}.{a.name}") for a in node.names)):
            self.add(node, "forbidden-import",
                     f"import from {mod!r}; allowed: {', '.join(ALLOWED_IMPORTS)}")
        for a in node.names:
            if a.name == "*":
                self.add(node, "star-import", f"'from {mod} import *' hides what is used")
            elif a.name.startswith("_"):
                self.add(node, "private-import", f"import of private name {a.name!r}")
            elif a.name in FORBIDDEN_ATTRS:
                self.add(node, "forbidden-attribute",
                         f"import of {a.name!r} ({FORBIDDEN_ATTRS[a.name]})")

    # -- names and attributes
    def visit_Name(self, node: ast.Name) -> None:
        if node.id in FORBIDDEN_NAMES:
            self.add(node, "forbidden-name", f"use of {node.id!r} ({FORBIDDEN_NAMES[node.id]})")
        elif node.id.startswith("__") and node.id.endswith("__"):
            self.add(node, "dunder-name", f"use of dunder name {node.id!r}")

    def visit_Attribute(self, node: ast.Attribute) -> None:
        attr = node.attr
        if attr.startswith("__") and attr.endswith("__"):
            self.add(node, "dunder-attribute", f"access to dunder attribute {attr!r}")
        elif attr.startswith("_"):
            self.add(node, "private-attribute", f"access to private attribute {attr!r}")
        elif attr in FORBIDDEN_ATTRS:
            self.add(node, "forbidden-attribute", f"access to {attr!r} ({FORBIDDEN_ATTRS[attr]})")
        self.generic_visit(node)

    def visit_Constant(self, node: ast.Constant) -> None:
        if isinstance(node.value, str) and _DUNDER_STR.search(node.value):
            self.add(node, "dunder-string", "string mentions a dunder name (format/getattr trick)")
        if isinstance(node.value, bytes) and len(node.value) > 10_000:
            self.add(node, "huge-constant", "very large bytes constant")

    def visit_Call(self, node: ast.Call) -> None:
        f = node.func
        if isinstance(f, ast.Name) and f.id in ("getattr", "hasattr"):
            name = node.args[1] if len(node.args) > 1 else None
            if not (isinstance(name, ast.Constant) and isinstance(name.value, str)
                    and not name.value.startswith("_")):
                self.add(node, "dynamic-getattr",
                         f"{f.id}() needs a literal, public attribute name")
        if isinstance(f, ast.Name) and f.id == "type" and len(node.args) != 1:
            self.add(node, "type-construction", "type() with more than one argument builds classes")
        self.generic_visit(node)

    # -- statements that have no place in a rule
    def visit_ClassDef(self, node: ast.ClassDef) -> None:
        self.add(node, "class-definition", "classes are not allowed in a rule")
        self.generic_visit(node)

    def visit_AsyncFunctionDef(self, node: ast.AsyncFunctionDef) -> None:
        self.add(node, "async", "async functions are not allowed")
        self.generic_visit(node)

    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:
        for d in node.decorator_list:
            self.add(d, "decorator", "decorators are not allowed")
        self.generic_visit(node)

    def visit_Global(self, node: ast.Global) -> None:
        self.add(node, "global", "global statements are not allowed")

    def visit_Nonlocal(self, node: ast.Nonlocal) -> None:
        self.add(node, "global", "nonlocal statements are not allowed")

    def visit_Yield(self, node: ast.Yield) -> None:
        self.add(node, "generator", "a rule returns an array; yield makes it a generator")

    visit_YieldFrom = visit_Yield

    def visit_Await(self, node: ast.Await) -> None:
        self.add(node, "async", "await is not allowed")

    def visit_While(self, node: ast.While) -> None:
        test = node.test
        if isinstance(test, ast.Constant) and test.value and not any(
                isinstance(n, (ast.Break, ast.Return, ast.Raise)) for n in ast.walk(node)):
            self.add(node, "infinite-loop", "'while True' without break/return never ends")
        self.generic_visit(node)

    # -- ctx must stay untouched
    def _check_target(self, target: ast.AST) -> None:
        root = target
        while isinstance(root, (ast.Attribute, ast.Subscript)):
            root = root.value
        if isinstance(root, ast.Name) and root.id in self.ctx_names and root is not target:
            self.add(target, "mutates-ctx", f"assignment into {root.id!r}: a rule must not mutate ctx")

    def visit_Assign(self, node: ast.Assign) -> None:
        stack = list(node.targets)
        while stack:
            t = stack.pop()
            if isinstance(t, (ast.Tuple, ast.List)):
                stack += t.elts
            elif isinstance(t, ast.Starred):
                stack.append(t.value)
            else:
                self._check_target(t)
        self.generic_visit(node)

    def visit_AugAssign(self, node: ast.AugAssign) -> None:
        self._check_target(node.target)
        self.generic_visit(node)

    visit_AnnAssign = visit_AugAssign

    def visit_Delete(self, node: ast.Delete) -> None:
        for t in node.targets:
            self._check_target(t)
        self.generic_visit(node)


_TOP_OK = (ast.Import, ast.ImportFrom, ast.FunctionDef, ast.Assign, ast.AnnAssign)


def check_source(code: str) -> list[Finding]:
    """All findings for ``code`` (empty list = passes). Errors reject; warnings inform."""
    if len(code) > MAX_CODE_CHARS:
        return [Finding("too-long", f"code is {len(code)} characters; the limit is {MAX_CODE_CHARS}")]
    try:
        tree = ast.parse(code, filename="<candidate>", mode="exec")
    except SyntaxError as e:
        return [Finding("syntax", f"does not parse: {e.msg}", e.lineno or 0, e.offset or 0)]
    except ValueError as e:  # e.g. null bytes
        return [Finding("syntax", f"does not parse: {e}")]

    chk = _Checker()
    checks = []
    for i, stmt in enumerate(tree.body):
        is_doc = (i == 0 and isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant)
                  and isinstance(stmt.value.value, str))
        if is_doc:
            continue
        if not isinstance(stmt, _TOP_OK):
            chk.add(stmt, "top-level-statement",
                    f"top-level {type(stmt).__name__} statement; only imports, constants and "
                    "function definitions may appear at module level")
        if isinstance(stmt, ast.FunctionDef):
            if stmt.name == "check":
                checks.append(stmt)
            elif not stmt.name.startswith("_"):
                chk.add(stmt, "public-helper",
                        f"public function {stmt.name!r}: helpers must be private (_{stmt.name})")
        if isinstance(stmt, (ast.Assign, ast.AnnAssign)):
            targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target]
            if not all(isinstance(t, ast.Name) for t in targets):
                chk.add(stmt, "top-level-statement", "module-level assignment to something other than a name")
            elif any(t.id == "check" for t in targets if isinstance(t, ast.Name)):
                chk.add(stmt, "check-signature", "'check' must be a function definition")
    if not checks:
        chk.add(None, "no-check", "no top-level function 'check(ctx)' is defined")
    elif len(checks) > 1:
        chk.add(checks[1], "duplicate-check", "'check' is defined more than once")
    else:
        fn = checks[0]
        a = fn.args
        n_pos = len(a.posonlyargs) + len(a.args)
        if n_pos != 1 or a.vararg or a.kwarg or a.kwonlyargs or a.defaults:
            chk.add(fn, "check-signature",
                    "the rule signature is exactly 'def check(ctx: RuleContext) -> np.ndarray'")
        if n_pos >= 1:
            chk.ctx_names.add((a.posonlyargs + a.args)[0].arg)
        if not any(isinstance(n, ast.Return) and n.value is not None for n in ast.walk(fn)):
            chk.add(fn, "no-return", "check() never returns a value (it must return bool [K])")
    chk.visit(tree)
    return sorted(chk.findings, key=lambda f: (f.line, f.col, f.code))


def errors(findings: list[Finding]) -> list[Finding]:
    return [f for f in findings if f.severity == "error"]
