"""docker-compose.yml and the two Dockerfiles, checked without a Docker engine.

The compose file must be valid against the Compose Specification's JSON
schema (a copy in tests/data: CI has only the repository), describe the
two services as the product needs them, and every command the images run
(CMD, compose ``command``, healthchecks) must exist in this project.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import jsonschema
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
SCHEMA = ROOT / "tests" / "data" / "compose-spec.json"
PACKAGES = {"shared": ROOT / "shared", "backend": ROOT / "backend", "frontend": ROOT / "frontend"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def dockerfile(service: dict) -> Path:
    build = service["build"]
    return (ROOT / build["context"] / build["dockerfile"]).resolve()


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", "\n".join(line for line in path.read_text().splitlines() if not line.startswith("#")))
    return [(m[1].upper(), m[2].strip()) for m in re.finditer(r"^\s*(\w+)\s+(.*)$", text, re.M)]


def exec_form(args: str) -> list[str]:
    return json.loads(args) if args.startswith("[") else shlex.split(args)


def console_scripts() -> dict[str, tuple[str, str]]:
    """Console script -> (package folder that declares it, ``module:function``)."""
    scripts = {}
    for name, folder in PACKAGES.items():
        project = tomllib.loads((folder / "pyproject.toml").read_text())["project"]
        scripts.update({script: (name, target) for script, target in project.get("scripts", {}).items()})
    return scripts


def test_the_compose_file_is_valid_against_the_compose_specification(compose):
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft7Validator.check_schema(schema)
    errors = sorted(jsonschema.Draft7Validator(schema).iter_errors(compose), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{'/'.join(map(str, e.path))}: {e.message}" for e in errors)


def test_the_schema_validation_does_catch_mistakes(compose):
    schema = json.loads(SCHEMA.read_text())
    broken = json.loads(json.dumps(compose))
    broken["services"]["backend"]["restart"] = ["always"]  # must be a string
    broken["services"]["frontend"]["helthcheck"] = {}  # a typo
    assert len(list(jsonschema.Draft7Validator(schema).iter_errors(broken))) >= 2


def test_two_services_each_built_from_its_own_dockerfile_with_shared_in_the_context(compose):
    services = compose["services"]
    assert set(services) == {"backend", "frontend"}
    for name, service in services.items():
        assert service["build"]["context"] == ".", f"{name}: the context must hold shared/ too"
        assert dockerfile(service) == (ROOT / name / "Dockerfile").resolve()
        assert service["restart"] in ("always", "unless-stopped", "on-failure")
        health = service["healthcheck"]
        assert health["test"][0] == "CMD" and {"interval", "timeout", "retries"} <= health.keys()


def test_the_backend_may_schedule_its_loop_real_time(compose):
    assert compose["services"]["backend"]["cap_add"] == ["SYS_NICE"]  # afm/realtime.py
    assert "cap_add" not in compose["services"]["frontend"]


def test_the_deployed_service_runs_the_simulated_instrument_in_a_process_of_its_own(compose):
    # many viewers and the design jobs must not delay the loop (issue 14): the deployment runs it as afm dashboard does
    cmd = " ".join(exec_form(dict(instructions(dockerfile(compose["services"]["backend"])))["CMD"]))
    assert "afm serve " in cmd and " --loop-process" in cmd and "--target" not in cmd


def test_the_data_lives_in_a_named_volume(compose):
    backend = compose["services"]["backend"]
    mounts = [v.split(":") for v in backend["volumes"]]
    named = [(src, dst) for src, dst, *_ in mounts if not src.startswith((".", "/"))]
    assert named and named[0][1] == "/data" and named[0][0] in compose["volumes"]
    cmd = " ".join(exec_form(dict(instructions(dockerfile(backend)))["CMD"]))
    assert "--data /data" in cmd


def test_the_operator_token_reaches_both_services_as_a_secret(compose):
    (name,) = compose["secrets"]
    assert "environment" in compose["secrets"][name] or "file" in compose["secrets"][name]
    for service in compose["services"].values():
        assert name in service["secrets"]
    frontend = compose["services"]["frontend"]["command"]
    assert frontend[frontend.index("--token-file") + 1] == f"/run/secrets/{name}"
    backend_cmd = dict(instructions(dockerfile(compose["services"]["backend"])))["CMD"]
    assert f"/run/secrets/{name}" in backend_cmd and "AFM_OPERATOR_TOKEN" in backend_cmd


def test_the_ui_waits_for_a_healthy_backend_and_reaches_it_by_service_name(compose):
    frontend = compose["services"]["frontend"]
    assert frontend["depends_on"]["backend"]["condition"] == "service_healthy"
    backend_url = frontend["command"][frontend["command"].index("--backend") + 1]
    assert backend_url == "http://backend:8000"


@pytest.mark.parametrize("name", ["backend", "frontend"])
def test_each_image_copies_what_exists_and_installs_shared(compose, name):
    steps = instructions(dockerfile(compose["services"][name]))
    assert steps[0][0] == "FROM" and "python:3.11" in steps[0][1]
    copies = [exec_form(args)[:-1] for op, args in steps if op == "COPY"]
    sources = {src.rstrip("/") for group in copies for src in group}
    assert sources == {"shared", name}
    for src in sources:
        assert (ROOT / src / "pyproject.toml").exists()
    installs = " ".join(args for op, args in steps if op == "RUN" and "pip install" in args)
    assert "./shared" in installs and f"./{name}" in installs
    if name == "frontend":  # the UI never carries the backend
        assert "./backend" not in installs


def _commands(compose) -> list[tuple[str, list[str]]]:
    """Every command the containers run: CMD, compose commands, healthchecks; shell forms split on ``exec``."""
    found = []
    for name, service in compose["services"].items():
        steps = dict(instructions(dockerfile(service)))
        cmd = exec_form(steps["CMD"])
        if cmd[:2] == ["sh", "-c"]:
            cmd = shlex.split(cmd[2].rsplit("exec ", 1)[1])
        found.append((name, cmd))
        if "command" in service:
            found.append((name, list(service["command"])))
        found.append((name, service["healthcheck"]["test"][1:]))
    return found


def test_every_command_the_containers_run_exists_in_the_project(compose):
    scripts = console_scripts()
    for service, cmd in _commands(compose):
        program = cmd[0]
        if program == "python":
            assert cmd[1] == "-c", (service, cmd)
            compile(cmd[2], "<healthcheck>", "exec")  # valid Python, standard library only
            assert re.search(r"urlopen\('http://127\.0\.0\.1:(\d+)/", cmd[2]), cmd
            continue
        assert program in scripts, f"{service}: {program!r} is not a console script of the project"
        package, target = scripts[program]
        assert package == service, f"the {service} image runs {program!r}, a script of {package}/"
        module, function = target.split(":")
        source = PACKAGES[package] / Path(*module.split("."))
        path = source.with_suffix(".py") if source.with_suffix(".py").exists() else source / "__init__.py"
        assert re.search(rf"^def {function}\(", path.read_text(), re.M), f"{target} does not exist"


def test_the_commands_parse_with_the_real_command_lines(compose):
    """``afm serve`` and ``afm-ui`` accept exactly the options the images give them (``--help`` after them)."""
    bin_dir = Path(sys.executable).parent  # the environment under test (CI does not put it on PATH)
    for _service, cmd in _commands(compose):
        if cmd[0] == "python":
            continue
        exe = bin_dir / cmd[0]
        assert exe.exists(), f"{cmd[0]} is not installed (pip install -e backend -e frontend)"
        # --help last: each option before it is parsed and validated, nothing starts
        out = subprocess.run([str(exe), *cmd[1:], "--help"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, f"{cmd}: {out.stderr}"


def test_ports_agree_between_compose_images_and_healthchecks(compose):
    for name, service in compose["services"].items():
        steps = instructions(dockerfile(service))
        exposed = {int(args) for op, args in steps if op == "EXPOSE"}
        published = {int(p.rsplit(":", 1)[1]) for p in service["ports"]}
        health = int(re.search(r"127\.0\.0\.1:(\d+)", service["healthcheck"]["test"][-1])[1])
        assert exposed == published == {health}, name


def test_dockerignore_keeps_the_context_small():
    ignored = (ROOT / ".dockerignore").read_text().split()
    for heavy in (".git", ".venv", "artifacts", "tests"):
        assert heavy in ignored


def test_everything_a_service_refers_to_is_declared(compose):
    """What ``docker compose config`` would catch: undefined services, volumes, secrets."""
    services = compose["services"]
    for name, service in services.items():
        for other in service.get("depends_on", {}):
            assert other in services and other != name
        for secret in service.get("secrets", []):
            assert secret in compose.get("secrets", {}), f"{name}: undefined secret {secret}"
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if not source.startswith((".", "/", "~")):
                assert source in compose.get("volumes", {}), f"{name}: undefined volume {source}"
