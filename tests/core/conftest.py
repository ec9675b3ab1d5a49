import numpy as np
import pytest

from optcar_core.data.store import CorpusWriter
from optcar_core.dynamics import dbm


def _write_dbm_corpus(path, x0, actions, labels):
    """Roll the target DBM from states ``x0 (n, 7)`` under ``actions (n, T, 2)`` and write a corpus."""
    params, x, states = dbm.load_params(), x0, []
    for k in range(actions.shape[1]):
        states.append(dbm.to_state13(x))
        x = dbm.step(x, actions[:, k], params, 0.02)
    with CorpusWriter(path, metadata={"dt": 0.02}) as w:
        w.add(np.stack(states, 1).astype(np.float32), actions.astype(np.float32), labels=labels)
    return path


@pytest.fixture(scope="session")
def write_dbm_corpus():
    """A small real corpus of DBM rollouts: ``write_dbm_corpus(path, x0, actions, labels)``."""
    return _write_dbm_corpus


@pytest.fixture(scope="session")
def walk_corpus(tmp_path_factory, write_dbm_corpus):
    """48 DBM trajectories of 80 steps under random-walk commands: 80 - (20 + 10 + 1) + 1 = 50 windows
    each for a model of history 20 and horizon 10 (the trainer's tests)."""
    rng = np.random.default_rng(0)
    n, steps = 48, 80
    x = np.zeros((n, 7))
    x[:, 2] = rng.uniform(-3, 3, n)
    x[:, 3] = x[:, 6] = rng.uniform(0.5, 4.0, n)
    actions = np.zeros((n, steps, 2))
    actions[..., 0] = np.clip(3.0 + np.cumsum(rng.normal(0, 0.1, (n, steps)), 1), -2, 8)
    actions[..., 1] = np.clip(np.cumsum(rng.normal(0, 0.03, (n, steps)), 1), -0.41, 0.41)
    return write_dbm_corpus(tmp_path_factory.mktemp("corpus") / "dbm", x, actions, {"model": ["dbm"] * n})
