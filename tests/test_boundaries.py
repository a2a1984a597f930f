"""Architecture rules that a test can hold: the UI never imports the backend, the numerical floors import downward."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(folder: Path) -> list[tuple[Path, str]]:
    assert folder.is_dir(), f"{folder} is not a folder: a rule about a moved package would hold of nothing"
    found = []
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found += [(path, a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                found.append((path, node.module))
    return found


def test_frontend_imports_only_shared_never_backend():
    bad = [(p, m) for p, m in _imports(ROOT / "frontend") if m.split(".")[0] in {"afm", "backend"}]
    assert not bad, f"frontend/ imports backend code: {bad}"


def test_shared_imports_neither_side():
    bad = [(p, m) for p, m in _imports(ROOT / "shared") if m.split(".")[0] in {"afm", "afm_ui", "backend", "frontend"}]
    assert not bad, f"shared/ imports a side: {bad}"


def test_the_boundary_check_sees_a_violation(tmp_path):
    (tmp_path / "x.py").write_text("from afm.model import load_actuator\n")
    assert _imports(tmp_path) == [(tmp_path / "x.py", "afm.model")]


def test_the_numerical_floors_import_only_downward():
    # model <- analysis <- synthesis: the controller every synthesis produces lives in model/, so an analysis
    # never reaches up into synthesis for it
    below = {"model": {"analysis", "synthesis", "design"}, "analysis": {"synthesis", "design"}}
    for floor, above in below.items():
        bad = [
            (p, m)
            for p, m in _imports(ROOT / "backend" / "afm" / floor)
            if m.split(".")[:2] in (["afm", a] for a in above)
        ]
        assert not bad, f"afm.{floor} imports a floor above it: {bad}"


def test_the_supervisor_knows_the_loop_only_through_its_seam():
    # afm.plans.loop is the one door: the supervisor runs plans on any Loop, not on the simulator's insides;
    # the synthesis it needs (the PID tuning) runs in afm.plans.tuning, off the loop thread
    path = ROOT / "backend" / "afm" / "plans" / "supervisor.py"
    assert path.is_file(), path  # a rule about a file that moved would otherwise hold of nothing
    found = [m for p, m in _imports(path.parent) if p == path]
    assert "afm.plans.loop" in found
    assert not [m for m in found if m.startswith(("afm.simulation", "afm.targets", "afm.synthesis"))], found
