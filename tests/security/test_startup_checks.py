"""Issue 10, item 8: ``afm serve`` refuses a data folder it should not trust or cannot use, and logs no token.

Each bad folder is made for real (garbage written into the database file, a
read-only mount, a symbolic link, a world-writable folder with a planted
token) and ``afm serve`` is run on it as an operator would: exit status 2,
one clear message, no traceback.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from afm.service.security import check_data_folder, load_or_create_token, scrub_credentials
from afm.service.settings import SettingsError
from afm.store import Store, StoreError
from tests.security.conftest import read_only
from tests.service.conftest import _wait_healthy, clean_env

pytestmark = pytest.mark.slow

PLANTED = "planted-token-known-to-the-attacker-0123456789"


def afm_serve(data_dir: Path, timeout_s: float = 120) -> subprocess.CompletedProcess:
    """``afm serve`` on ``data_dir``, expected to refuse it (it is killed if it starts instead)."""
    try:
        return subprocess.run(
            [sys.executable, "-m", "afm.cli", "serve", "--port", "0", "--data", str(data_dir)],
            capture_output=True,
            text=True,
            env=clean_env(),
            timeout=timeout_s,
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"afm serve started on a folder it should refuse: {exc.stdout}")


def assert_refused(r: subprocess.CompletedProcess, *phrases: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    assert r.stderr.startswith("afm serve: error: "), r.stderr
    for phrase in phrases:
        assert phrase in r.stderr, r.stderr
    return r.stderr


def used_data_folder(tmp_path: Path) -> Path:
    """A data folder a service has used: its token, and a database with content (many audit events)."""
    data = tmp_path / "data"
    data.mkdir(mode=0o700)
    load_or_create_token(data / "operator-token")
    store = Store.open(data / "afm.sqlite3")
    try:
        for i in range(3000):
            store.log_event("test", f"event {i} " + "x" * 100, detail={"i": i})
    finally:
        store.close()
    return data


# --- a damaged database -----------------------------------------------------------------------------------------


def test_garbage_inside_the_database_is_refused_at_start_with_exit_2(tmp_path):
    data = used_data_folder(tmp_path)
    db = data / "afm.sqlite3"
    size = db.stat().st_size
    assert size > 4 * 65536
    with open(db, "r+b") as f:  # 64 KB of garbage in the middle of the file (the header stays valid)
        f.seek(size // 2 // 4096 * 4096)
        f.write(os.urandom(65536))
    with pytest.raises(StoreError, match=r"is damaged \(PRAGMA quick_check"):
        Store.open(db)
    err = assert_refused(afm_serve(data), "is damaged", "quick_check", "backup")
    assert str(db) in err


# --- a read-only data folder ------------------------------------------------------------------------------------


def test_a_read_only_data_folder_is_refused_with_exit_2(tmp_path):
    data = used_data_folder(tmp_path)
    with read_only(data):
        assert_refused(afm_serve(data), "read-only", str(data))


def test_an_empty_read_only_data_folder_is_refused_with_exit_2(tmp_path):
    data = tmp_path / "empty"
    data.mkdir(mode=0o700)
    with read_only(data):
        assert_refused(afm_serve(data), "read-only", str(data))


# --- the token file ---------------------------------------------------------------------------------------------


def test_a_symlinked_token_file_is_refused_and_its_target_left_alone(tmp_path):
    data = tmp_path / "data"
    data.mkdir(mode=0o700)
    victim = tmp_path / "victim.txt"
    victim.write_text(PLANTED + "\n")
    victim.chmod(0o644)
    (data / "operator-token").symlink_to(victim)
    with pytest.raises(SettingsError, match="symbolic link"):
        load_or_create_token(data / "operator-token")
    assert_refused(afm_serve(data), "symbolic link", "operator-token")
    assert victim.stat().st_mode & 0o777 == 0o644  # not chmod-ed through the link


def test_a_dangling_symlink_is_not_followed_to_create_a_file(tmp_path):
    data = tmp_path / "data"
    data.mkdir(mode=0o700)
    elsewhere = tmp_path / "would-be-created"
    (data / "operator-token").symlink_to(elsewhere)
    assert_refused(afm_serve(data), "symbolic link")
    assert not elsewhere.exists()


# --- a data folder others could have prepared -------------------------------------------------------------------


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o702])
def test_a_data_folder_others_can_write_with_a_planted_token_is_refused(tmp_path, mode):
    data = tmp_path / "shared"
    data.mkdir()
    (data / "operator-token").write_text(PLANTED + "\n")
    data.chmod(mode)
    with pytest.raises(SettingsError, match="chmod 700"):
        check_data_folder(data)
    err = assert_refused(afm_serve(data), "can be written by", f"chmod 700 {data}")
    assert PLANTED not in err
    data.chmod(0o700)  # fixed as the message says: the service starts (the token is the operator's own file)
    check_data_folder(data)


def test_a_data_folder_of_another_user_is_refused(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("giving a folder to another user needs root")
    data = tmp_path / "theirs"
    data.mkdir(mode=0o700)
    (data / "operator-token").write_text(PLANTED + "\n")
    os.chown(data, 54321, 54321)
    assert_refused(afm_serve(data), "belongs to user id 54321", "chown")


def test_a_token_file_of_another_user_is_refused(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("giving a file to another user needs root")
    data = tmp_path / "data"
    data.mkdir(mode=0o700)
    token = data / "operator-token"
    token.write_text(PLANTED + "\n")
    os.chown(token, 54321, 54321)
    assert_refused(afm_serve(data), "belongs to user id 54321", "operator-token")


# --- credentials in the access log ------------------------------------------------------------------------------


def test_credentials_in_urls_never_reach_the_access_log(tmp_path):
    data = tmp_path / "data"
    log_file = tmp_path / "serve.log"
    secret = "query-secret-" + os.urandom(8).hex()
    with open(log_file, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "afm.cli", "serve", "--port", "0", "--data", str(data)],
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
            env=clean_env(),
        )
    try:
        url = _wait_for_url(log_file, proc)
        _wait_healthy(url, time.monotonic() + 60, proc)
        token = (data / "operator-token").read_text().strip()
        with httpx.Client(base_url=url, timeout=30) as c:
            # the token in the query string is refused (401) ... and a few other credential spellings
            r = c.post(f"/api/loop/land?token={token}", json={}, headers={"X-AFM-Client": "leaky"})
            assert r.status_code == 401
            assert c.get(f"/api/health?access_token={secret}&key={secret}&api_key={secret}").status_code == 200
            # a good request with the token where it belongs: the header is never logged either
            assert c.get("/api/lease", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        with connect(url.replace("http", "ws") + f"/ws/telemetry?rate_hz=10&token={secret}") as ws:
            ws.recv()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    log = log_file.read_text()
    assert token not in log and secret not in log, log
    # the requests were logged, with the credentials masked
    assert re.search(r'"POST /api/loop/land\?token=\*\*\* HTTP/1.1" 401', log), log
    assert "access_token=***&key=***&api_key=***" in log
    assert "/ws/telemetry?rate_hz=10&token=***" in log


def test_scrub_credentials_masks_the_common_spellings():
    line = '127.0.0.1:5 - "GET /x?a=1&token=T1&access_token=T2&apiKey=T3&password=T4&b=2 HTTP/1.1" 200'
    out = scrub_credentials(line)
    assert not any(t in out for t in ("T1", "T2", "T3", "T4")) and "a=1" in out and "b=2" in out
    assert scrub_credentials("Authorization: Bearer abc.def") == "Authorization: ***"


def _wait_for_url(log_file: Path, proc: subprocess.Popen) -> str:
    deadline = time.monotonic() + 60
    while True:
        if m := re.search(r"afm serve: (http://\S+)", log_file.read_text()):
            return m[1]
        assert proc.poll() is None, f"afm serve exited: {log_file.read_text()}"
        assert time.monotonic() < deadline, "afm serve printed no URL"
        time.sleep(0.05)
