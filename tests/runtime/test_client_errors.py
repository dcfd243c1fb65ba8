"""Connecting to a policy server that is not there: one line naming the URI and the fix."""

from __future__ import annotations

import socket

import pytest

from tvfdit import cli
from tvfdit.client import PolicyClient, ServerError


@pytest.fixture
def closed_uri() -> str:
    """A local port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"ws://127.0.0.1:{port}"


def test_no_server_at_the_uri_names_it_and_how_to_start_one(closed_uri):
    with pytest.raises(ServerError) as err:
        PolicyClient(closed_uri, open_timeout_s=2.0)
    message = str(err.value)
    assert message.startswith(f"no policy server answers at {closed_uri} (ConnectionRefusedError")
    assert "tvfdit serve --checkpoint" in message


def test_a_uri_that_is_not_a_websocket_uri_says_so():
    with pytest.raises(ServerError, match=r"'127.0.0.1:8000' is not a websocket URI; give one like ws://"):
        PolicyClient("127.0.0.1:8000")


def test_tvfdit_run_to_a_server_that_is_not_running_is_one_line(closed_uri, capsys):
    assert cli.main(["run", "--server", closed_uri, "--seconds", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert closed_uri in err and "tvfdit serve --checkpoint" in err and "Traceback" not in err
