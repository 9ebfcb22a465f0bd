"""Fixtures; helpers live in tests/helpers.py."""
import os

import pytest
import submitit  # noqa: F401  (see below)
import torch

from helpers import ACT, OBS, make_batch
from torchrl_pql import make_pql_networks

# submitit configures logging when it is first imported (logging.config.dictConfig), and that closes every
# handler made before it. absl's handler (made when an OGBench environment first imports dm_control) closes the
# stream it was made with unless that stream is the current sys.stderr: made inside a test, that stream is
# pytest's capture file, and a test that uses capsys has replaced sys.stderr, so the file is closed and pytest
# cannot read it ("I/O operation on closed file", and the traceback is lost). A capsys test in test_datasets.py
# that first imported torchrl_pql.cli (which imports submitit) after an OGBench test hit that when only that file
# was collected (the other files import torchrl_pql.cli at collection); importing submitit here puts it first.


@pytest.fixture
def batch():
    return make_batch()


@pytest.fixture
def networks():
    torch.manual_seed(0)
    return make_pql_networks(OBS, ACT, hidden_sizes=[32, 32])


@pytest.fixture
def no_network(monkeypatch):
    """Internet connections fail as they do offline (name lookups and TCP connects);
    local sockets (multiprocessing) still work. Tests that could reach a hub use it.
    The Hugging Face client's retries (Minari's remote) go on without their waits."""
    import socket

    import huggingface_hub.utils._http as hf_http

    def refuse(*args, **kwargs):
        raise OSError("network is unreachable (blocked by the test)")

    real_connect = socket.socket.connect

    def connect(self, address):
        if self.family in (socket.AF_INET, socket.AF_INET6):
            refuse()
        return real_connect(self, address)

    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(hf_http.time, "sleep", lambda seconds: None)


ISOLATED = ("WANDB_MODE", "MINARI_DATASETS_PATH", "D4RL_DATASET_DIR")


@pytest.fixture(autouse=True)
def environment_does_not_leak():
    """A test may set these only through monkeypatch: the next test sees what this one saw."""
    before = {key: os.environ.get(key) for key in ISOLATED}
    yield
    after = {key: os.environ.get(key) for key in ISOLATED}
    assert after == before, f"the test changed the process environment: {before} -> {after}"
