"""The library's structure: one `Robot` contract for what the online loop drives, no import cycle,
the driver's policy loading without the training package, scripts that do not edit sys.path."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_robots_share_the_robot_contract():
    from srcp_jax import robots
    from srcp_jax.training import online

    for cls in (robots.RealRobot, robots.SafeSimRobot, robots.LearnedRobot):
        assert issubclass(cls, robots.Robot), cls
    # the physics-fitted simulator is driven behind the safety layer (reset / step of its own)
    assert isinstance(robots.SafeSimRobot(robots.PhysicsSim()), robots.Robot)
    # the old import paths still name the same classes
    from srcp_jax import physics_fit

    assert online.LearnedRobot is robots.LearnedRobot and online.SafeSimRobot is robots.SafeSimRobot
    assert physics_fit.PhysicsSim is robots.PhysicsSim


def _import_graph(pkg: Path) -> dict:
    mods = {}
    for p in pkg.rglob("*.py"):
        name = ".".join(p.relative_to(pkg.parent).with_suffix("").parts)
        mods[name[: -len(".__init__")] if name.endswith(".__init__") else name] = p
    graph = {m: set() for m in mods}
    for m, p in mods.items():
        pkg_name = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.Import):
                names = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom):
                mod = n.module or ""
                if n.level:
                    mod = ".".join(pkg_name.split(".")[: len(pkg_name.split(".")) - n.level + 1] + ([mod] if mod else []))
                names = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in mods else mod for a in n.names]
            else:
                continue
            for t in names:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != m:
                    graph[m].add(t)
    return graph


def test_the_library_has_no_import_cycle():
    graph = _import_graph(ROOT / "srcp_jax")
    state, cycles = {}, []

    def visit(v, path):
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                cycles.append(path[path.index(w):] + [w])
            elif w not in state:
                visit(w, path + [w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v, [v])
    assert not cycles, cycles


def test_policy_loading_does_not_import_training():
    code = ("import sys, srcp_jax.policy; "
            "bad = [m for m in sys.modules if m.startswith('srcp_jax.training')]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_scripts_do_not_edit_sys_path():
    tracked = subprocess.run(["git", "ls-files", "experiments/*.py", "benchmarks/*.py"], cwd=ROOT,
                             capture_output=True, text=True)
    files = tracked.stdout.split() if tracked.returncode == 0 and tracked.stdout else \
        [str(p.relative_to(ROOT)) for d in ("experiments", "benchmarks") for p in (ROOT / d).glob("*.py")]
    offenders = [f for f in files if "sys.path.insert" in (ROOT / f).read_text()]
    assert not offenders, offenders


def test_console_scripts_name_script_mains():
    """Every [project.scripts] command names experiments/<script>.py and a main(argv=None) in it."""
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"srcp-reproduce", "srcp-evaluate", "srcp-online", "srcp-pretrain"} <= set(scripts)
    for cmd, target in scripts.items():
        module, func = target.split(":")
        pkg, name = module.split(".")
        assert pkg == "experiments", cmd
        assert f"def {func}(argv=None)" in (ROOT / "experiments" / f"{name}.py").read_text(), cmd
    r = subprocess.run([sys.executable, "-m", "experiments.evaluate", "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and "--controller" in r.stdout, r.stderr[-500:]
