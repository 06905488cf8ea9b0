"""The folder layout is the architecture: layers import only downwards, roles never import each other."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Bottom up; a package may import its own layer's shared packages and any layer below.
LAYERS = {
    "protocol": 0,
    "runtime": 1,
    "crowd_env": 2, "networks": 2,
    "actors": 3, "replay": 3, "learner": 3, "reward_model": 3,
    "deploy": 4,
    "navistar": 5,
}
ROLES = {"actors", "replay", "learner", "reward_model"}


def project_imports(package: str) -> dict[str, set[str]]:
    """file -> the project packages it imports (module level, in functions and under TYPE_CHECKING alike)."""
    out: dict[str, set[str]] = {}
    for path in sorted((REPO / package).rglob("*.py")):
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else []
            found |= {n.split(".")[0] for n in names if n.split(".")[0] in LAYERS}
        out[str(path.relative_to(REPO))] = found - {package}
    return out


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_imports_only_go_down(package):
    wrong = {}
    for file, imported in project_imports(package).items():
        bad = {p for p in imported if LAYERS[p] > LAYERS[package]
               or (LAYERS[p] == LAYERS[package] and (p in ROLES or package in ROLES))}
        if bad:
            wrong[file] = sorted(bad)
    assert not wrong, f"imports from a higher layer or another role: {wrong}"


def test_protocol_imports_nothing_of_the_project():
    assert not any(project_imports("protocol").values())
    # the scanner sees imports in functions too (else the checks above would pass on anything)
    assert {"actors", "learner", "replay", "reward_model"} <= project_imports("navistar")["navistar/runners/spare.py"]


@pytest.mark.parametrize("role", sorted(ROLES))
def test_every_role_owns_its_process_entrypoint(role):
    tree = ast.parse((REPO / role / "main.py").read_text())
    mains = [n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("run_")]
    assert mains, f"{role}/main.py has no run_* process main"


def test_one_command_line():
    """The CLI is the only argparse entrypoint of the roles (no second set of flags to learn)."""
    for package in (*ROLES, "runtime", "protocol", "deploy"):
        for path in (REPO / package).rglob("*.py"):
            assert "argparse" not in path.read_text(), f"{path.relative_to(REPO)} parses its own command line"


def test_stateful_roles_share_one_save_restore_interface(tmp_path):
    """The learner loop, the replay store and the reward model are Saveable (runtime.interfaces), and a
    part built on a folder holding nothing restores nothing."""
    from learner.main import LearnerLoop
    from replay.store import ReplayConfig, ReplayStore
    from reward_model.config import RewardModelConfig
    from reward_model.service import RewardModel
    from runtime.interfaces import Saveable

    for cls in (LearnerLoop, ReplayStore, RewardModel):
        assert all(callable(getattr(cls, name, None)) for name in ("save", "restore")), cls
    store = ReplayStore(ReplayConfig(capacity=8, min_size_to_sample=1), tmp_path / "replay")
    model = RewardModel(RewardModelConfig(hidden=(4,)), 2, 0.25)
    assert isinstance(store, Saveable) and isinstance(model, Saveable)
    assert not store.restore() and not model.restore()


def test_ci_runs_the_readmes_test_command():
    """.ci/run runs README quick start's command 2 (install + test suite) as written, -p no:cacheprovider aside."""
    readme = (REPO / "README.md").read_text().splitlines()
    (heading,) = [i for i, line in enumerate(readme) if line.startswith("# 2. install, then run the test suite")]
    command = readme[heading + 1]
    assert command.startswith("./scripts/install.sh && .venv/bin/python -m pytest"), command
    ci = [line for line in (REPO / ".ci" / "run").read_text().splitlines() if line.startswith("./scripts/install.sh")]
    assert ci == [f"{command} -p no:cacheprovider || status=$?"], (command, ci)
