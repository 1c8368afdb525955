"""The package installs as designed: envs/ and transforms/ become torchrl_stitch subpackages."""

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import torchrl_stitch.envs
import torchrl_stitch.transforms

ROOT = Path(__file__).resolve().parents[1]


def test_subpackages_import_from_the_repository_folders():
    assert Path(torchrl_stitch.envs.__file__).parent == ROOT / "envs"
    assert Path(torchrl_stitch.transforms.__file__).parent == ROOT / "transforms"


def test_wheel_has_no_top_level_envs_or_transforms(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
    )
    (wheel,) = tmp_path.glob("torchrl_stitch-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top_level == {"torchrl_stitch"}
    assert "torchrl_stitch/envs/driving_env.py" in names
    assert "torchrl_stitch/transforms/__init__.py" in names


def imported(modules: str, watched: set[str]) -> list[str]:
    """Which of the ``watched`` top-level packages a fresh interpreter holds after importing
    ``modules`` (comma-separated)."""
    code = (
        f"import sys, {modules}; "
        f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({sorted(watched)!r})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=ROOT
    )
    return ast.literal_eval(out.stdout)


def test_the_transforms_and_stitchers_import_no_simulator_pygame_or_hydra():
    watched = {"highway_env", "pygame", "hydra", "omegaconf"}
    assert imported("torchrl_stitch.transforms, torchrl_stitch.stitching", watched) == []


def test_the_stages_libraries_import_scikit_learn_only_for_a_figure():
    """scikit-learn (the t-SNE figures) costs a second of every process that imports it: the
    stitch, encode and downstream stages start without it."""
    stages = "torchrl_stitch.training.stitch, torchrl_stitch.downstream, torchrl_stitch.analysis"
    assert imported(stages, {"sklearn"}) == []


def test_the_data_tables_import_neither_torch_nor_the_simulator():
    tables = "torchrl_stitch.registry, torchrl_stitch.layout, torchrl_stitch.stage_names"
    assert imported(tables, {"highway_env", "torch"}) == []


def test_no_module_of_the_package_imports_one_that_imports_it():
    """The import graph of ``torchrl_stitch`` (every ``from torchrl_stitch... import``, at
    module level or in a function) has no cycle between two modules."""
    folders = {"torchrl_stitch": ROOT / "torchrl_stitch", "torchrl_stitch.envs": ROOT / "envs"}
    folders["torchrl_stitch.transforms"] = ROOT / "transforms"
    modules = {}
    for package, folder in folders.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            modules[name] = path
    graph = {}
    for name, path in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                edges.add(node.module)
        graph[name] = {e for e in edges if e in modules and e != name}
    cycles = [(a, b) for a in graph for b in graph[a] if a in graph.get(b, ())]
    assert cycles == []
