"""models/shipped.py: every checkpoint in the package has its model card beside it, and the card agrees
with the file (data, scale, epochs, validation errors, sha256, the command that made it)."""

from __future__ import annotations

import re

import pytest

from optcar_core.models import shipped
from optcar_core.models.checkpoint import load_checkpoint

CHECKPOINTS = sorted(shipped.SHIPPED_DIR.glob("*.pt"))


def test_the_package_ships_checkpoints_and_each_is_listed():
    assert CHECKPOINTS, f"no checkpoint in {shipped.SHIPPED_DIR}"
    # shipped_names lists only checkpoints with a card: a file without one would drop out silently.
    assert shipped.shipped_names() == [p.stem for p in CHECKPOINTS]


@pytest.mark.parametrize("path", CHECKPOINTS, ids=[p.stem for p in CHECKPOINTS])
def test_each_card_holds_what_the_checkpoint_is(path):
    card_path = path.with_suffix(".md")
    assert card_path.is_file(), f"{path.name} has no model card {card_path.name} beside it"
    card = card_path.read_text()
    _, meta = load_checkpoint(path)
    assert card.startswith(f"# Model card: {path.stem}\n")
    assert re.search(r"^- \*\*scale: \w+\*\*", card, re.M), "the scale"
    assert re.search(r"^- data: \S", card, re.M) and f"`{meta['data_manifest_hash']}`" in card, "the data"
    assert f"- epochs: {meta['epochs']} (" in card, "the epochs, as the checkpoint records them"
    assert f"- sha256: `{shipped.sha256(path)}`" in card, "the sha256 of the file as shipped"
    # The validation errors of the last epoch: position ADE/FDE for a forward model, command errors for IKD.
    rows = dict(re.findall(r"^\| (\w+) \| ([-0-9.e]+) \|$", card, re.M))
    wanted = ("ade_pos_50", "fde_pos_50") if meta["train_config"]["model"]["arch"] != "ikd" else ()
    assert "val_loss" in rows and all(k in rows for k in wanted), sorted(rows)
    assert "Made with:" in card and "optcar experiments train --scale" in card, "the command"
