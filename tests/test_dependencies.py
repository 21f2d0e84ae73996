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


# runtime imports that belong to an optional extra (pip install 'helixhost[EXTRA]'): the feature is off by default
# and its module says what to install when it is asked for (issue 24: the OPC UA server)
EXTRA_IMPORTS = {"asyncua": "opcua", "cryptography": "opcua"}   # cryptography: the server's certificate


def test_every_runtime_import_is_a_declared_dependency():
    imports = runtime_imports()
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for mod, extra in EXTRA_IMPORTS.items():
        assert any(_norm(r.split("=")[0].split(">")[0].split("<")[0]) == _norm(mod) for r in extras.get(extra, [])), \
            f"{mod} is imported for the extra {extra!r}, which does not list it"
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
