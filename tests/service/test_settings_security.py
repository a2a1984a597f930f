"""Settings, the operator token file, the control lease, and ``afm serve`` argument checks."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest

from afm.service.routers import find_non_finite
from afm.service.security import Lease, LeaseConflict, load_or_create_token, resolve_operator_token, tokens_match
from afm.service.settings import Settings, SettingsError, parse_target

from .conftest import clean_env, serve_in_thread

TOKEN = "t" * 32


@pytest.mark.parametrize(
    ("text", "kind", "address"),
    [("sim", "sim", None), ("tcp://10.0.0.5:5020", "tcp", "10.0.0.5:5020"), ("tcp://[::1]:80", "tcp", "[::1]:80")],
)
def test_target_forms(text, kind, address):
    t = parse_target(text)
    assert (t.kind, t.address) == (kind, address)


@pytest.mark.parametrize("text", ["", "simulator", "tcp://host", "tcp://host:0", "tcp://host:70000", "udp://h:1"])
def test_bad_targets_are_named(text):
    with pytest.raises(SettingsError, match="'sim' or 'tcp://HOST:PORT'"):
        parse_target(text)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"port": 65536}, "port must be"),
        ({"lease_s": 0}, "lease duration"),
        ({"lease_s": float("nan")}, "lease duration"),
        ({"operator_token": "short"}, "at least 16"),
        ({"operator_token": "x" * 20 + " y"}, "without spaces"),
        ({"target": "tcp://h"}, "tcp://HOST:PORT"),
        ({"sim_speed": 0.5}, r"sim_speed \(simulated seconds per second\) must be a number between 1 and 10"),
        ({"sim_speed": 11}, "sim_speed .* between 1 and 10, got 11"),
        ({"sim_speed": float("nan")}, "sim_speed .* got nan"),
        ({"sim_speed": True}, "sim_speed .* got True"),
        ({"target": "tcp://192.0.2.7:5020", "sim_speed": 4}, "sim_speed applies to the simulated target only"),
    ],
)
def test_bad_settings_are_refused(tmp_path, kwargs, message):
    with pytest.raises(SettingsError, match=message):
        Settings(data_dir=tmp_path, **kwargs)


def test_from_env_reads_the_token_and_data_dir_and_lets_options_win(tmp_path):
    env = {"AFM_OPERATOR_TOKEN": TOKEN, "AFM_DATA_DIR": str(tmp_path / "env")}
    s = Settings.from_env(env, port=9000, target=None)
    assert (s.operator_token, s.data_dir, s.port, s.target) == (TOKEN, tmp_path / "env", 9000, "sim")
    assert Settings.from_env(env, data_dir=tmp_path / "cli").data_dir == tmp_path / "cli"
    assert Settings.from_env({"HOME": str(tmp_path)}).operator_token is None


def test_token_file_is_created_private_and_reused(tmp_path):
    path = tmp_path / "operator-token"
    first = load_or_create_token(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(first) >= 32
    assert load_or_create_token(path) == first
    other = load_or_create_token(tmp_path / "other-token")
    assert other != first  # random, not a constant


def test_token_file_survives_a_strict_umask_and_loose_files_are_tightened(tmp_path):
    old = os.umask(0o777)
    try:
        token = load_or_create_token(tmp_path / "a")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a").stat().st_mode) == 0o600
    assert load_or_create_token(tmp_path / "a") == token
    loose = tmp_path / "b"
    loose.write_text("u" * 40 + "\n")
    loose.chmod(0o644)
    assert load_or_create_token(loose) == "u" * 40
    assert stat.S_IMODE(loose.stat().st_mode) == 0o600


def test_an_unusable_token_file_is_named(tmp_path):
    (tmp_path / "operator-token").write_text("abc\n")
    with pytest.raises(SettingsError, match=r"token in .*operator-token must be at least 16"):
        load_or_create_token(tmp_path / "operator-token")


def test_env_token_wins_and_no_file_is_written(tmp_path):
    token, source = resolve_operator_token(Settings(data_dir=tmp_path, operator_token=TOKEN))
    assert token == TOKEN and "AFM_OPERATOR_TOKEN" in source
    assert not (tmp_path / "operator-token").exists()


def test_token_comparison():
    assert tokens_match(TOKEN, TOKEN)
    assert not tokens_match(TOKEN[:-1], TOKEN)
    assert not tokens_match("", TOKEN)


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_lease_is_exclusive_renewed_by_use_and_lapses():
    clock = FakeClock()
    lease = Lease(30, clock=clock)
    info, new, alice_id = lease.acquire("alice")
    assert new and info.holder == "alice" and info.expires_in_s == pytest.approx(30)
    clock.t += 20
    with pytest.raises(LeaseConflict, match=r"control is held by 'alice' until \d{4}-\d\d-\d\dT.*Z \(10 s left\)"):
        lease.acquire("bob")
    _, new, renewed_id = lease.acquire("alice", alice_id)  # a control request renews it
    assert not new and renewed_id == alice_id
    clock.t += 25  # 45 s after the first grant, 25 s after the renewal
    assert lease.info().holder == "alice"
    with pytest.raises(LeaseConflict):
        lease.release("bob")
    clock.t += 6  # lapsed
    assert not lease.info().held
    info, new, bob_id = lease.acquire("bob")
    assert new and info.holder == "bob" and bob_id != alice_id
    info, released = lease.release("bob", bob_id)
    assert released and not info.held
    assert lease.release("bob") == (info, False)  # releasing a free lease is fine


def test_the_lease_is_bound_to_its_secret_id_not_to_the_public_name():
    lease = Lease(30, clock=FakeClock())
    _, _, alice_id = lease.acquire("alice")
    assert lease.info().holder == "alice"  # the name is public (GET /api/lease shows it) ...
    for stolen in (None, "", "guess", alice_id[:-1]):  # ... so knowing it gives nothing
        with pytest.raises(LeaseConflict, match="does not carry that lease's id"):
            lease.acquire("alice", stolen)
        with pytest.raises(LeaseConflict):
            lease.release("alice", stolen)
    with pytest.raises(LeaseConflict):  # nor does the id under another name
        lease.acquire("mallory", alice_id)
    assert lease.acquire("alice", alice_id)[2] == alice_id


def test_non_finite_numbers_are_located():
    assert find_non_finite(b'{"a": {"b": [1, 2, Infinity]}}') == (("a", "b", 2), "Infinity")
    assert find_non_finite(b'{"x": -1e999}') == (("x",), "-1e999")
    assert find_non_finite(b'{"x": 1e300, "y": [NaN]}') == (("y", 0), "NaN")
    assert find_non_finite(b'{"x": 1.5}') is None
    assert find_non_finite(b"{not json") is None


def test_health_reports_the_configured_target_without_a_loop(tmp_path):
    with serve_in_thread(tmp_path, target="tcp://192.0.2.1:5020") as svc, svc.client() as client:
        h = client.get("/api/health").json()
    assert h["target_kind"] == "tcp" and h["target_address"] == "192.0.2.1:5020"
    assert (h["status"], h["target_online"], h["loop_mode"], h["loop_rate_hz"]) == ("degraded", False, "offline", 0)


def test_client_names_are_checked(tmp_path):
    with serve_in_thread(tmp_path, operator_token=TOKEN) as svc, svc.client() as client:
        del client.headers["X-AFM-Client"]
        assert client.post("/api/lease").json()["holder"] == "anonymous"
        client.delete("/api/lease")
        r = client.post("/api/lease", headers={"X-AFM-Client": "x" * 65})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["header", "X-AFM-Client"]
        r = client.post("/api/lease", headers={"x-afm-client": "lab pc 2"})  # header names ignore case
        assert r.json()["holder"] == "lab pc 2"


def afm(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "afm.cli", *args], capture_output=True, text=True, timeout=60, env=env or clean_env()
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--port", "70000"], "--port: must be in 0..65535"),
        (["--port", "eighty"], "--port: must be an integer"),
        (["--target", "tcp://nohost"], "--target: target must be 'sim' or 'tcp://HOST:PORT'"),
        (["--target", "hardware"], "--target: target must be"),
        (["--sim-speed", "20"], "sim_speed (simulated seconds per second) must be a number between 1 and 10, got 20"),
        (["--sim-speed", "fast"], "--sim-speed: invalid float value: 'fast'"),
        (["--lease-s", "0"], "lease duration must be between 0 and 3600 s, got 0.0"),
        (["--lease-s", "7200"], "lease duration must be between 0 and 3600 s, got 7200.0"),
        (["--lease-s", "nan"], "lease duration must be between 0 and 3600 s, got nan"),
    ],
)
def test_serve_refuses_bad_options(args, message, tmp_path):
    r = afm("serve", "--data", str(tmp_path), *args)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr


def test_serve_refuses_a_bad_environment_and_a_busy_data_folder(tmp_path):
    r = afm("serve", "--data", str(tmp_path), env=clean_env(AFM_OPERATOR_TOKEN="short"))
    assert r.returncode == 2 and "operator token must be at least 16" in r.stderr
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = afm("serve", "--port", "0", "--data", str(blocker / "sub"))
    assert r.returncode == 2 and "cannot use the data folder" in r.stderr and "Traceback" not in r.stderr
