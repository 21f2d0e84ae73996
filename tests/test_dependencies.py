"""Everything helixhost and helixsim import at run time is a declared runtime dependency (pyproject
``[project].dependencies``), and the report's inside-the-model test names what is missing instead of
dying with a ModuleNotFoundError deep inside trimesh (issue 9: the first command a new user runs)."""
from __future__ import annotations

import ast
import importlib.metadata as md
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# trimesh features helixhost uses whose packages trimesh imports only when the feature runs
LAZY = {
    "scipy": "mesh.split / connected components (helixhost.model repair)",
    "networkx": "trimesh.repair.fix_winding, mesh graphs (helixhost.model repair), 3MF scenes",
    "manifold3d": "trimesh.boolean with engine='manifold' (helixhost.builtin propeller)",
    "lxml": "3MF loading (helixhost.model)",
    "rtree": "trimesh ray queries without embree (helixhost.report inside_voxels)",
}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def declared() -> dict[str, str]:
    """{normalised distribution name: requirement} of [project].dependencies."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    return {_norm(re.match(r"[A-Za-z0-9_.\-]+", d).group(0)): d for d in deps}


def runtime_imports() -> dict[str, list[str]]:
    """{top-level module: [file:line, ...]} of every absolute import in helixhost/ and sim/ (also inside functions)."""
    out: dict[str, list[str]] = {}
    for folder in ("helixhost", "sim"):
        for p in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(p.read_text(), str(p))
            for node in ast.walk(tree):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for n in names:
                    out.setdefault(n.split(".")[0], []).append(f"{p.relative_to(ROOT)}:{node.lineno}")
    return out


# runtime imports that belong to an optional extra (pip install 'helixhost[EXTRA]'): the feature is off by default,
# imports its package where it is used (helixhost.extras.need, or an import inside a function) and says what to
# install when it is asked for: {top-level module: (extra, distribution)}
EXTRA_IMPORTS = {
    "asyncua": ("opcua", "asyncua"), "cryptography": ("opcua", "cryptography"),   # issue 24: the OPC UA server
    "reportlab": ("record", "reportlab"),                    # issue 22: the build record's PDF
    "zxingcpp": ("record", "zxing-cpp"),                     # the parts' Data Matrix marks (writer)
    "pylibdmtx": ("record", "pylibdmtx"),                    # ... read back (over the system's libdmtx)
    "paho": ("plant", "paho-mqtt"),                          # issue 24: events to the plant's MQTT broker
}


def _req_name(r: str) -> str:
    return _norm(re.match(r"[A-Za-z0-9_.\-]+", r).group(0))


def extras_declared() -> dict[str, set[str]]:
    """{extra: {normalised distribution names}} of [project.optional-dependencies]."""
    opt = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    return {k: {_req_name(r) for r in v} for k, v in opt.items()}


def extra_uses() -> list[tuple[str, str | None, str, bool]]:
    """Every use of an extra's module in helixhost/ and sim/: (top-level module, extra named by a
    helixhost.extras.need("module", "extra", ...) call or None for a plain import, where, at module level?)."""
    out = []
    for folder in ("helixhost", "sim"):
        for p in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(p.read_text(), str(p))
            top = set()
            for node in tree.body:           # module level, also inside a top-level try/if/with
                top.update(id(n) for n in ast.walk(node) if not isinstance(node, (ast.FunctionDef,
                                                                                  ast.AsyncFunctionDef, ast.ClassDef)))
            for node in ast.walk(tree):
                where = f"{p.relative_to(ROOT)}:{getattr(node, 'lineno', 0)}"
                if isinstance(node, ast.Import):
                    mods = [(a.name, None) for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mods = [(node.module, None)]
                elif isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == \
                        "need" and len(node.args) >= 2 and all(isinstance(a, ast.Constant) and isinstance(a.value, str) for a in node.args[:2]):
                    mods = [(node.args[0].value, node.args[1].value)]
                else:
                    continue
                for m, extra in mods:
                    if m.split(".")[0] in EXTRA_IMPORTS:
                        out.append((m.split(".")[0], extra, where, id(node) in top))
    return out


def test_extras_are_imported_where_used_and_declared():
    """A plain install (the README's first command) has no extra: none of their modules may be imported at
    a module's top (that module, and whatever imports it, would fail), each belongs to the extra that names
    it, helixhost.extras.EXTRAS says the same as pyproject, and [test] holds every extra (the suite tests them)."""
    from helixhost.extras import EXTRAS
    extras = extras_declared()
    for mod, (extra, dist) in EXTRA_IMPORTS.items():
        assert _norm(dist) in extras.get(extra, set()), f"{mod} is imported for the extra {extra!r}, which does " \
                                                        f"not list {dist}"
        assert _norm(dist) not in declared(), f"{dist} is in [project].dependencies and in the extra {extra!r}"
    uses = extra_uses()
    assert {u[0] for u in uses} >= {"reportlab", "zxingcpp", "pylibdmtx", "paho", "asyncua"}, uses   # the scan sees them
    problems = [f"{where}: {mod} imported at module level (a plain install fails importing it)"
                for mod, _, where, top in uses if top]
    problems += [f"{where}: need({mod!r}, {extra!r}) but {mod} belongs to the extra {EXTRA_IMPORTS[mod][0]!r}"
                 for mod, extra, where, _ in uses if extra is not None and extra != EXTRA_IMPORTS[mod][0]]
    assert not problems, "\n".join(problems)
    assert {k: {_norm(d) for d in v} for k, v in EXTRAS.items()} == {k: v for k, v in extras.items() if k != "test"}
    for extra, dists in extras.items():
        assert dists <= extras["test"], f"[test] lacks {sorted(dists - extras['test'])} of the extra {extra!r}"


def test_every_runtime_import_is_a_declared_dependency():
    imports = runtime_imports()
    for mod in EXTRA_IMPORTS:
        imports.pop(mod, None)
    assert {"numpy", "trimesh", "aiohttp", "pymodbus"} <= set(imports), sorted(imports)   # the scan sees them
    dists = md.packages_distributions()
    deps = declared()
    problems = []
    for mod, where in sorted(imports.items()):
        if mod in sys.stdlib_module_names or mod in ("helixhost", "helixsim"):
            continue
        owners = [_norm(d) for d in dists.get(mod, [])]
        if not owners:
            problems.append(f"{mod} (imported at {where[0]}) is not installed here and no declared dependency "
                            f"provides it")
        elif not any(o in deps for o in owners):
            problems.append(f"{mod} (imported at {where[0]}) comes from {owners}, which is not in "
                            f"[project].dependencies of pyproject.toml")
    assert not problems, "\n".join(problems)


def test_lazy_trimesh_backends_are_declared():
    deps = declared()
    missing = [f"{d}: {why}" for d, why in LAZY.items() if _norm(d) not in deps]
    assert not missing, "runtime features need these, add them to [project].dependencies:\n" + "\n".join(missing)
    # embree where embreex ships wheels; the rtree fallback everywhere (a marker-less requirement)
    assert "embreex" in deps and ";" in deps["embreex"], deps.get("embreex")
    assert ";" not in deps["rtree"], deps["rtree"]


_INSIDE = """
import sys
for m in sys.argv[1].split(","):
    if m:
        sys.modules[m] = None                  # "import m" fails, whatever this machine has installed
import numpy as np, trimesh
from helixhost import report as R
box = trimesh.creation.box(extents=[4.0, 4.0, 4.0])
box.apply_translation([50.0, 0.0, 2.0])
try:
    grid = R.inside_voxels(box, np.array([94, -6, -2]), (12, 12, 12), 0.5)
except R.ReportError as e:
    print("ERROR", e)
    sys.exit(3)
print(R.ray_backend(), int(grid.sum()))
"""


def _inside(block: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _INSIDE, block], capture_output=True, text=True, timeout=120)


def test_inside_test_runs_on_the_rtree_fallback_without_embree():
    # the 4 mm cube from x 48..52, y -2..2, z 0..4 covers 8 x 8 x 8 of the 12^3 half-mm voxels from (47, -3, -1)
    r = _inside("embreex,trimesh.ray.ray_pyembree")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.split() == ["rtree", str(8 ** 3)], r.stdout


def test_inside_test_without_any_ray_backend_says_what_to_install():
    r = _inside("embreex,trimesh.ray.ray_pyembree,rtree,rtree.index")
    assert r.returncode == 3, r.stdout + r.stderr
    assert "ERROR" in r.stdout and "pip install rtree" in r.stdout and "embreex" in r.stdout, r.stdout
