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
