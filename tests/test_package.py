"""Packaging and import rules: cheap import, no backend initialised, one-way dependencies."""
import ast
import pathlib
import subprocess
import sys

import plgslam

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_import_is_fast_and_loads_no_backend():
    code = ("import time, sys; t = time.perf_counter(); import plgslam; dt = time.perf_counter() - t; "
            "print(dt, 'warp' in sys.modules, 'taichi' in sys.modules, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert float(out[0]) < 0.5
    assert out[1:] == ["False", "False", "False"]


def test_torch_ops_do_not_initialise_warp_or_taichi():
    code = ("import sys, torch; from plgslam import ops; L = ops.PlaneLayout(((3, 3, 3),), 2); "
            "ops.triplane_sample(torch.rand(4, 3), L.init_features(), L, backend='torch'); "
            "print('warp' in sys.modules, 'taichi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_kernels_and_bindings_install_inside_the_package():
    import plgslam.bindings
    import plgslam.kernels
    assert pathlib.Path(plgslam.kernels.__file__).parent.name == "kernels"
    assert plgslam.bindings.__name__ == "plgslam.bindings"
    import importlib.util
    assert importlib.util.find_spec("bindings") is None or "site-packages" not in str(importlib.util.find_spec("bindings").origin)


def _imports(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = "." * node.level + (node.module or "")
            names.add(base)
    return names


def test_dependency_rules():
    """kernels -> torch/numpy/warp/taichi; bindings -> kernels; SLAM modules -> ops only."""
    for f in (ROOT / "kernels").rglob("*.py"):
        for name in _imports(f):
            assert "bindings" not in name and not name.startswith("plgslam"), f"{f} imports {name}"
            assert not name.startswith("..." ), f"{f} imports {name}"
    for f in (ROOT / "bindings").rglob("*.py"):
        for name in _imports(f):
            assert not name.startswith("plgslam") and "slam" not in name, f"{f} imports {name}"
    for f in (ROOT / "plgslam").rglob("*.py"):
        if f.name == "ops.py":
            continue
        for name in _imports(f):
            assert ".kernels" not in name and ".bindings" not in name, f"{f} imports {name} (use plgslam.ops)"


def test_version():
    assert plgslam.__version__
