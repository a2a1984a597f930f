"""Starting the UI: the token, its options, ``afm ui`` as a launcher only."""

from __future__ import annotations

import ast
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from afm_shared.paths import default_data_dir
from afm_ui.app import UIConfig, UIError, start_viser
from afm_ui.cli import build_parser, resolve_token

ROOT = Path(__file__).resolve().parents[2]


def test_the_token_file_option_wins(tmp_path):
    f = tmp_path / "tok"
    f.write_text("  file-token-0123456789  \n")
    token, source = resolve_token({"AFM_OPERATOR_TOKEN": "env-token-0123456789"}, f)
    assert token == "file-token-0123456789" and str(f) in source


def test_then_the_environment_then_the_backends_token_file(tmp_path):
    assert resolve_token({"AFM_OPERATOR_TOKEN": "env-token-0123456789"}, None)[0] == "env-token-0123456789"
    (tmp_path / "operator-token").write_text("data-token-0123456789\n")
    token, source = resolve_token({"AFM_DATA_DIR": str(tmp_path)}, None)
    assert token == "data-token-0123456789" and "operator-token" in source


def test_without_a_token_the_ui_watches_only(tmp_path):
    token, source = resolve_token({"AFM_DATA_DIR": str(tmp_path)}, None)
    assert token is None and "watching only" in source


def test_an_unreadable_token_file_is_a_clear_error(tmp_path):
    with pytest.raises(UIError, match="cannot read the token file"):
        resolve_token({}, tmp_path / "missing")
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(UIError, match="is empty"):
        resolve_token({}, tmp_path / "empty")


def test_the_data_folder_is_found_as_the_backend_finds_it(tmp_path):
    assert default_data_dir({"AFM_DATA_DIR": "/d"}) == Path("/d")
    assert default_data_dir({"XDG_DATA_HOME": "/x"}) == Path("/x/afm")
    assert default_data_dir({}) == Path.home() / ".local" / "share" / "afm"


def test_options_and_their_validation(capsys):
    args = build_parser().parse_args(["--backend", "http://b:1/", "--port", "9000", "--token-file", "t"])
    assert (args.backend, args.port, args.token_file) == ("http://b:1", 9000, Path("t"))
    for bad in (["--port", "0"], ["--backend", "ftp://x"], ["--rate", "-1"], ["--rate", "1e-300"], ["--rate", "6e4"]):
        with pytest.raises(SystemExit) as info:
            build_parser().parse_args(bad)
        assert info.value.code == 2
    err = capsys.readouterr().err
    assert "error" in err and "--rate: must be from 0.001 to 50000 samples per second, got '6e4'" in err


def test_a_busy_port_is_refused_instead_of_silently_moving():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(UIError, match=f"port {port} is already in use"):
            start_viser(UIConfig(port=port))


def test_afm_ui_is_a_launcher_that_never_imports_the_frontend():
    tree = ast.parse((ROOT / "backend" / "afm" / "cli" / "ui.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not any(m.split(".")[0] == "afm_ui" for m in imported)


def test_afm_ui_passes_every_option_through():
    out = subprocess.run(
        [sys.executable, "-m", "afm.cli", "ui", "--help"], capture_output=True, text=True, timeout=120, check=True
    )
    assert "--token-file" in out.stdout and "--backend" in out.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "afm.cli", "ui", "--port", "x"], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and "--port" in bad.stderr


def test_console_scripts_are_declared():
    text = (ROOT / "frontend" / "pyproject.toml").read_text()
    assert 'afm-ui = "afm_ui.cli:main"' in text
    assert (ROOT / "frontend" / "afm_ui" / "__main__.py").exists()


def test_a_login_link_needs_the_operator_token(tmp_path, monkeypatch, capsys):
    from afm_ui.cli import main

    monkeypatch.delenv("AFM_OPERATOR_TOKEN", raising=False)
    monkeypatch.setenv("AFM_DATA_DIR", str(tmp_path))  # no operator-token file there
    assert main(["--login-link", "--port", "1"]) == 2
    assert "--login-link needs the operator token" in capsys.readouterr().err


def test_login_link_and_allowed_hosts_are_options():
    args = build_parser().parse_args(["--login-link", "--allowed-host", "lab.example", "--allowed-host", "p:443"])
    assert args.login_link and args.allowed_host == ["lab.example", "p:443"]
    assert not build_parser().parse_args([]).login_link
