"""The package layout (issue 10): imports run one way down the data flow, the simulator depends on the
wire and drive specs only, every module path of the flat layout still exports its old public names, and
pyproject installs every package folder.

Imports are read from the source with ``ast`` (not from what happens to be loaded), so a lazy import inside
a function counts as much as one at the top of a module.
"""
from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "helixhost"
SIM = ROOT / "sim"

# stage of each package, down the flow: a module may import its own stage and earlier ones, never later ones
STAGES = {
    "helixhost": 0, "helixhost.config": 0, "helixhost.aiotasks": 0,   # aiotasks: stopping a background task
    "helixhost.extras": 0,           # an optional extra's package imported where a feature needs it
    "helixhost.geometry": 1,
    "helixhost.datapath": 2,
    "helixhost.planning": 2,         # build planning: packing and estimates over geometry and the firing planner
    "helixhost.calibration": 2,      # commissioning jobs and readings -> profile: geometry and the firing planner
    "helixhost.wire": 3,
    "helixhost.motion": 4,
    "helixhost.host": 5,
    "helixhost.qualify": 5,          # hardware qualification: talks to the devices beside the host, not through it
    "helixhost.commands": 6, "helixhost.cli": 6,
}
# what the simulator may use of the host package: the specs of the two devices it plays, and the config reader
SIM_ALLOWED = ("helixhost.config", "helixhost.wire", "helixhost.motion.cia402", "helixhost.motion.maps")
SIM_FORBIDDEN = ("helixhost.wire.link",)

NAMES_FILE = Path(__file__).parent / "data" / "public_names_387e46a.json"
OLD = json.loads(NAMES_FILE.read_text())["modules"]
COMPAT = sorted(p.stem for p in (PKG / "_compat").glob("*.py") if p.stem != "__init__")


def module_name(path: Path, root: Path, top: str) -> tuple[str, bool]:
    rel = path.relative_to(root).with_suffix("")
    parts = [top, *rel.parts]
    is_pkg = parts[-1] == "__init__"
    if is_pkg:
        parts = parts[:-1]
    return ".".join(parts), is_pkg


def is_module(name: str) -> bool:
    """Is the dotted name a module or package of helixhost (in the source tree, old paths included)?"""
    parts = name.split(".")
    if parts[0] != "helixhost":
        return False
    base = ROOT.joinpath(*parts)
    compat = PKG / "_compat" / f"{parts[1]}.py" if len(parts) == 2 else None
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file() or bool(compat and compat.is_file())


def imports_of(path: Path, name: str, is_pkg: bool) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = name if is_pkg else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            for a in node.names:             # from pkg import x: x may be a module of pkg (from . import x is)
                sub = f"{mod}.{a.name}"
                out.append((node.lineno, sub if node.module is None or is_module(sub) else mod))
    return out


def stage_of(mod: str) -> int | None:
    """Stage of a module; None for a module no stage holds (``helixhost`` itself holds only ``__init__``)."""
    if mod == "helixhost":
        return 0
    best = None
    for prefix, stage in STAGES.items():
        if prefix == "helixhost":
            continue
        if (mod == prefix or mod.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, stage)
    return None if best is None else best[1]


def package_modules():
    for path in sorted(PKG.rglob("*.py")):
        if "_compat" in path.parts:
            continue
        yield path, *module_name(path, PKG, "helixhost")


def test_the_layout_is_what_this_test_knows():
    """Every package folder has a stage; a new folder must be placed in the flow here first."""
    for path, name, is_pkg in package_modules():
        assert stage_of(name) is not None, (f"{path.relative_to(ROOT)}: {name} is in no stage of the flow; put it "
                                            f"in the package of its stage (geometry, datapath, wire, motion, host) "
                                            f"or, for a new package, add it to STAGES in this test")


def test_imports_run_down_the_flow():
    bad = []
    for path, name, is_pkg in package_modules():
        mine = stage_of(name)
        if mine is None:
            continue                         # reported by test_the_layout_is_what_this_test_knows
        for line, mod in imports_of(path, name, is_pkg):
            if not mod.startswith("helixhost"):
                continue
            if mod.split(".")[1:2] and mod.split(".")[1] in COMPAT:
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {mod}, an old path kept for "
                           f"compatibility; import where the code lives now")
                continue
            theirs = stage_of(mod)
            if theirs is not None and theirs > mine:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {name} (stage {mine}) imports {mod} (stage {theirs}), "
                           f"against the flow")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_wrong_way_import(tmp_path):
    """The checker itself: an upward import, relative or absolute, is resolved and flagged."""
    f = tmp_path / "slicer.py"
    f.write_text("from ..host.store import JobStore\nimport helixhost.wire\nfrom . import machine\n"
                 "from helixhost import host\nfrom helixhost import __version__\n")
    got = imports_of(f, "helixhost.geometry.slicer", False)
    assert got == [(1, "helixhost.host.store"), (2, "helixhost.wire"), (3, "helixhost.geometry.machine"),
                   (4, "helixhost.host"), (5, "helixhost")]
    assert [stage_of(m) for _, m in got] == [5, 3, 1, 5, 0]
    assert stage_of("helixhost.newstage") is None              # a new top-level module: placed nowhere yet
    assert stage_of("helixhost.config") == 0 and stage_of("helixhost.host.printing.sync") == 5


def test_sim_depends_on_the_specs_only():
    bad = []
    for path in sorted(SIM.rglob("*.py")):
        name, is_pkg = module_name(path, SIM, "helixsim")
        for line, mod in imports_of(path, name, is_pkg):
            if not mod.startswith("helixhost"):
                continue
            ok = any(mod == a or mod.startswith(a + ".") for a in SIM_ALLOWED)
            if not ok or any(mod == f or mod.startswith(f + ".") for f in SIM_FORBIDDEN):
                bad.append(f"sim/{path.relative_to(SIM)}:{line}: imports {mod}; the simulator may use only "
                           f"{', '.join(SIM_ALLOWED)}")
    assert not bad, "\n".join(bad)


def test_the_simulator_loads_no_host_code():
    """What really gets imported (a fresh interpreter), not only what the source says."""
    code = ("import sys, helixsim.__main__, helixsim.drive, helixsim.inkjet, helixsim.control;"
            "print(sorted(m for m in sys.modules if m.startswith(('helixhost.host', 'helixhost.commands'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.parametrize("old", sorted(OLD))
def test_old_import_paths_export_their_old_names(old):
    mod = importlib.import_module(old)
    missing = [n for n in OLD[old] if not hasattr(mod, n)]
    assert not missing, f"{old} no longer exports {missing} (names it had at 387e46a)"


def test_the_names_file_covers_the_contract():
    """The recorded names are the base commit's (a spot check of the contract's names in it)."""
    assert "Machine" in OLD["helixhost.machine"] and "HelixSlicer" in OLD["helixhost.slicer"]
    assert {"FrameDecoder", "encode", "encode_line_blocks"} <= set(OLD["helixhost.protocol"])
    assert {"firing", "FiringPlanner"} <= set(OLD["helixhost.datapath"])
    assert {"PrintController", "PrintError"} <= set(OLD["helixhost.printer"])
    assert {"Engine", "make_app"} <= set(OLD["helixhost.api"])


@pytest.mark.parametrize("old", COMPAT)
def test_old_paths_are_marked_thin_reexports(old):
    path = PKG / "_compat" / f"{old}.py"
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    assert "compatibility" in doc and "helixhost." in doc, f"{path}: say it is kept for compatibility and where"
    body = [n for n in ast.parse(path.read_text()).body if not isinstance(n, (ast.Expr, ast.Import, ast.ImportFrom))]
    assert len(body) <= 1, f"{path}: a re-export module holds no code of its own"
    assert f"helixhost.{old}" in OLD, f"{path}: helixhost.{old} was not a module at the base commit"


def test_public_names_keep_their_identity():
    """Old and new paths give the same objects (not copies that could drift apart)."""
    from helixhost.geometry.machine import Machine
    from helixhost.host.printing import PrintController
    from helixhost.wire.frames import FrameDecoder
    import helixhost.machine
    import helixhost.printer
    import helixhost.protocol
    assert helixhost.machine.Machine is Machine
    assert helixhost.protocol.FrameDecoder is FrameDecoder
    assert helixhost.printer.PrintController is PrintController


def test_pyproject_installs_every_package_folder():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {module_name(p, PKG, "helixhost")[0] for p in PKG.rglob("__init__.py")}
    assert folders - listed == set(), f"pyproject.toml [tool.setuptools] packages misses {sorted(folders - listed)}"


def test_no_module_is_too_long():
    """The guide is about 600 lines a module; the exceptions are named here, with the reason."""
    allowed = {
        "helixhost/host/api.py": "the HTTP handlers, one per route, kept together with the route table",
        "helixhost/wire/link.py": "transport and reliability are one state machine (window, RTO, credits)",
        "helixhost/motion/drive.py": "the CiA 402 client: state machine, poll and watchdog share one connection",
        "helixhost/host/access.py": "keys, roles, one-shot tokens, backoff and the audit middleware: the one gate "
                                    "every request passes; to be split by concern (issue 15 follow-up)",
        "helixhost/host/printing/controller.py": "the sequence of a print (commands, job task, segment, sender, "
                                                 "monitor, pause) is one state machine over stop/pause/wake",
    }
    long = {}
    for path, name, _ in package_modules():
        n = len(path.read_text().splitlines())
        rel = str(path.relative_to(ROOT))
        if n > 650 and rel not in allowed:
            long[rel] = n
    assert not long, f"modules over ~600 lines: {long}"


# ---------------------------------------------------------------------------------------------------------------
# size limits (issue 21): no class in helixhost/ or sim/ over 500 lines, no module over 700 non-blank lines, and
# PrintController (the sequence of a print) at most 400 lines
# ---------------------------------------------------------------------------------------------------------------
MAX_CLASS_LINES = 500
MAX_MODULE_NONBLANK = 700
MAX_CONTROLLER_LINES = 400
CONTROLLER = ("helixhost/host/printing/controller.py", "PrintController")
# being split by another engineer of issue 21 right now: their checks below are xfail (not strict) until the
# split is merged; then the lead empties these two tables and every check is strict
SPLITTING_CLASSES: dict = {}
SPLITTING_MODULES: dict = {}


def source_files():
    """Every module of helixhost/ (old paths under _compat/ included: they are modules too) and sim/."""
    for top in (PKG, SIM):
        for path in sorted(top.rglob("*.py")):
            yield str(path.relative_to(ROOT)), path


def class_sizes() -> dict:
    """(module path, class name) -> lines from ``class`` to its last line, nested classes included."""
    out = {}
    for rel, path in source_files():
        for node in ast.walk(ast.parse(path.read_text(), rel)):
            if isinstance(node, ast.ClassDef):
                out[(rel, node.name)] = node.end_lineno - node.lineno + 1
    return out


def nonblank_lines(path: Path) -> int:
    return sum(1 for line in path.read_text().splitlines() if line.strip())


def test_no_class_is_over_500_lines():
    big = {f"{rel}: {name}": n for (rel, name), n in class_sizes().items()
           if n > MAX_CLASS_LINES and (rel, name) not in SPLITTING_CLASSES}
    assert not big, (f"classes over {MAX_CLASS_LINES} lines: {big}; split them by concern (a part the class "
                     f"holds and calls, tested alone)")


def test_no_module_is_over_700_nonblank_lines():
    big = {rel: n for rel, path in source_files()
           if (n := nonblank_lines(path)) > MAX_MODULE_NONBLANK and rel not in SPLITTING_MODULES}
    assert not big, f"modules over {MAX_MODULE_NONBLANK} non-blank lines: {big}; split them by concern"


@pytest.mark.xfail(CONTROLLER in SPLITTING_CLASSES, strict=False,
                   reason=f"PrintController is being split by {SPLITTING_CLASSES.get(CONTROLLER)} (issue 21)")
def test_print_controller_is_at_most_400_lines():
    n = class_sizes().get(CONTROLLER)
    assert n is not None, f"{CONTROLLER[1]} is no longer in {CONTROLLER[0]}: update this test"
    assert n <= MAX_CONTROLLER_LINES, (f"{CONTROLLER[1]} is {n} lines (at most {MAX_CONTROLLER_LINES}): the "
                                       f"sequence of a job over its parts, the parts in their own modules")


@pytest.mark.parametrize("rel,name", [
    pytest.param(rel, name, marks=pytest.mark.xfail(strict=False, reason=f"{name} ({rel}) is being split by "
                                                    f"{owner} (issue 21)"))
    for (rel, name), owner in sorted(SPLITTING_CLASSES.items())])
def test_a_class_being_split_is_under_500_lines(rel, name):
    n = class_sizes().get((rel, name))
    assert n is not None and n <= MAX_CLASS_LINES, f"{name} ({rel}) is {n} lines, over {MAX_CLASS_LINES}"


@pytest.mark.parametrize("rel", [
    pytest.param(rel, marks=pytest.mark.xfail(strict=False, reason=f"{rel} is being split by {owner} (issue 21)"))
    for rel, owner in sorted(SPLITTING_MODULES.items())])
def test_a_module_being_split_is_under_700_nonblank_lines(rel):
    n = nonblank_lines(ROOT / rel) if (ROOT / rel).is_file() else 0
    assert n <= MAX_MODULE_NONBLANK, f"{rel} is {n} non-blank lines, over {MAX_MODULE_NONBLANK}"


def test_the_size_checks_see_a_big_class_and_module(tmp_path):
    """The counting itself, on a file made here: a class's lines run from ``class`` to its last line, blank
    lines count for a class but not for a module."""
    f = tmp_path / "big.py"
    f.write_text("class Big:\n" + "    x = 1\n\n" * 300 + "\n\n\nclass Small:\n    pass\n")
    sizes = {n.name: n.end_lineno - n.lineno + 1 for n in ast.walk(ast.parse(f.read_text()))
             if isinstance(n, ast.ClassDef)}
    assert sizes == {"Big": 600, "Small": 2}
    assert nonblank_lines(f) == 1 + 300 + 2
# ------------------------------------------------------------------------------------------------
# import circles (issue 21): none anywhere in helixhost/ or sim/, counting imports inside functions
# ------------------------------------------------------------------------------------------------
def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of helixhost/helixsim it imports (any import anywhere in the file, relative ones
    resolved; old paths of helixhost/_compat/ under the names they are imported by)."""
    files = []
    for path in sorted(PKG.rglob("*.py")):
        if "_compat" in path.parts:
            if path.stem == "__init__":
                continue
            files.append((path, f"helixhost.{path.stem}", False))
        else:
            files.append((path, *module_name(path, PKG, "helixhost")))
    files += [(path, *module_name(path, SIM, "helixsim")) for path in sorted(SIM.rglob("*.py"))]
    known = {name for _, name, _ in files}
    graph: dict[str, set[str]] = {name: set() for name in known}
    for path, name, is_pkg in files:
        for _, mod in imports_of(path, name, is_pkg):
            while mod and mod not in known:            # helixhost.x.y.Name -> the module that holds it
                mod = mod.rpartition(".")[0]
            if mod and mod != name:
                graph[name].add(mod)
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    """No two modules of helixhost/ or sim/ import each other, directly or around a circle, at the top of the
    module or inside a function: a function-level import that dodges a circle at import time still ties the
    two modules together (neither can be read, tested or replaced alone)."""
    graph = import_graph()
    circles = import_circles(graph)
    text = []
    for comp in circles:
        members = set(comp)
        edges = [f"    {a} -> {b}" for a in comp for b in sorted(graph[a] & members)]
        text.append(f"  {len(comp)} modules import each other: {', '.join(comp)}\n" + "\n".join(edges))
    assert not circles, ("import circles (break each: move what both need one floor down, e.g. into "
                         "helixhost.host.http for the API's route modules):\n" + "\n".join(text))


def test_the_circle_checker_sees_a_function_level_circle(tmp_path):
    """The checker itself: a circle closed by an import inside a function is found, a one-way chain is not."""
    a, b, c = tmp_path / "a.py", tmp_path / "b.py", tmp_path / "c.py"
    a.write_text("from . import b\n")
    b.write_text("def f():\n    from .c import g\n    return g\n")
    c.write_text("def g():\n    from .a import x\n")
    graph = {}
    for p in (a, b, c):
        graph[f"pkg.{p.stem}"] = {m for _, m in imports_of(p, f"pkg.{p.stem}", False)
                                  if m.startswith("pkg.")} - {f"pkg.{p.stem}"}
    assert graph == {"pkg.a": {"pkg.b"}, "pkg.b": {"pkg.c"}, "pkg.c": {"pkg.a"}}
    assert import_circles(graph) == [["pkg.a", "pkg.b", "pkg.c"]]
    graph["pkg.c"] = set()
    assert import_circles(graph) == []
