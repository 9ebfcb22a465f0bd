"""Fixtures; helpers live in tests/helpers.py."""
import os
import pathlib
import types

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


LOOPBACK = {"localhost", "127.0.0.1", "::1"}


@pytest.fixture(autouse=True)
def no_network(process_state_does_not_leak, monkeypatch):  # the state check outlives monkeypatch's undo
    """Every test: connections to other hosts fail as they do offline (name lookups and TCP
    connects); loopback and local sockets (multiprocessing, wandb's service) still work. The
    Hugging Face client's retries (Minari's remote) go on without their waits. Subprocesses a
    test starts are not covered: they train on local files only."""
    import socket

    import huggingface_hub.utils._http as hf_http

    def refuse(*args, **kwargs):
        raise OSError("network is unreachable (blocked by the test)")

    real_getaddrinfo, real_connect, real_create = socket.getaddrinfo, socket.socket.connect, socket.create_connection

    def getaddrinfo(host, *args, **kwargs):
        if host is None or host in LOOPBACK:
            return real_getaddrinfo(host, *args, **kwargs)
        refuse()

    def connect(self, address):
        if self.family in (socket.AF_INET, socket.AF_INET6) and address[0] not in LOOPBACK:
            refuse()
        return real_connect(self, address)

    def create_connection(address, *args, **kwargs):
        if address[0] not in LOOPBACK:
            refuse()
        return real_create(address, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    monkeypatch.setattr(socket, "create_connection", create_connection)
    monkeypatch.setattr(socket.socket, "connect", connect)
    # its own ``time`` only: ``hf_http.time`` is the time module, whose ``sleep`` every poll loop uses
    monkeypatch.setattr(hf_http, "time", types.SimpleNamespace(sleep=lambda seconds: None))


# torch.compile's caches go to the checkout's pytest cache, not the user's global inductor cache
# (kept between runs, so a second run compiles warm; a clean clone, as in CI, starts cold).
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "torchinductor"))

# Third-party modules that set environment variables when first imported (gymnasium-robotics imports
# pygame's settings, SDL_AUDIODRIVER; jax sets TPU_SKIP_MDS_QUERY and TF_CPP_MIN_LOG_LEVEL): imported
# here, before the first test's snapshot, so that no test is blamed for an import.
for _module in ("gymnasium_robotics", "minari.data_collector", "jax"):
    __import__(_module)


# One torch thread for the suite (a test that needs more sets trainer.threads): its networks are tiny,
# one thread runs them faster than two, and a two-thread OpenMP team beside other CPU work waits for its
# descheduled partner at every parallel operation (a 32-unit MLP's step took 133 ms instead of 2.5 on
# the 2-core machine beside two training runs).
torch.set_num_threads(1)


def process_state() -> dict:
    """What a test must leave as it found it: the environment variables (but pytest's own and
    inductor's private bookkeeping), torch's thread count and whether this thread flushes
    denormal floats (torch has no getter: a probe)."""
    return {
        "environment": {k: v for k, v in os.environ.items() if k != "PYTEST_CURRENT_TEST" and not k.startswith("_TORCHINDUCTOR")},
        "torch threads": torch.get_num_threads(),
        "denormals flushed": bool((torch.tensor([1e-39]) * 1.0 == 0).item()),
    }


@pytest.fixture(autouse=True)
def process_state_does_not_leak():
    """A test may change these only through monkeypatch (which restores them): the next test
    sees what this one saw. A library call that changes them fails the test that made it."""
    before = process_state()
    yield
    after = process_state()
    changed = {key: (before[key], after[key]) for key in before if before[key] != after[key]}
    if "environment" in changed:
        old, new = changed["environment"]
        changed["environment"] = {k: (old.get(k), new.get(k)) for k in old.keys() | new.keys() if old.get(k) != new.get(k)}
    assert not changed, f"the test changed the process state (before, after): {changed}"
