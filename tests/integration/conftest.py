"""The integration tests run the stack as separate processes over DDS: every one of them is ``slow``
(``make test-fast`` leaves them out; CI runs everything)."""

from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        if HERE in Path(item.path).resolve().parents:
            item.add_marker(pytest.mark.slow)
