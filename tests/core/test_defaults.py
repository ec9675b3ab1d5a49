"""optcar_core.defaults: the shared defaults (dt, M, N, the figure-8 amplitude rule, the device from a
name), cheap to import, and the one copy that every other module uses."""

import subprocess
import sys

import pytest
import torch

from optcar_core import defaults
from optcar_core.defaults import (
    DT,
    HISTORY,
    HORIZON,
    LOW_TRACTION_AMPLITUDE,
    ROAD_AMPLITUDE,
    figure8_amplitude,
    main,
    resolve_device,
)


def test_the_values():
    assert DT == 0.02 and isinstance(DT, float)
    assert HISTORY == 250 and isinstance(HISTORY, int)  # M: 5 s of history
    assert HORIZON == 50 and isinstance(HORIZON, int)  # N: 1 s ahead
    assert HISTORY * DT == pytest.approx(5.0) and HORIZON * DT == pytest.approx(1.0)
    assert set(defaults.__all__) >= {"DT", "HISTORY", "HORIZON", "ROAD_AMPLITUDE", "LOW_TRACTION_AMPLITUDE",
                                     "figure8_amplitude", "resolve_device"}
    assert all(hasattr(defaults, name) for name in defaults.__all__)


def test_the_amplitude_rule():
    assert figure8_amplitude("road") == ROAD_AMPLITUDE == 8.3
    for terrain in ("wet_grass_slope", "cart_pulling", "grass", "roadside"):
        assert figure8_amplitude(terrain) == LOW_TRACTION_AMPLITUDE == 15.0
    for bad in ("", None, 3):
        with pytest.raises(ValueError, match="terrain must be a non-empty name"):
            figure8_amplitude(bad)


def test_the_amplitude_entry_point(capsys):
    assert main(["amplitude", "road"]) == 0 and capsys.readouterr().out.strip() == "8.3"
    assert main(["amplitude"]) == 2 and "usage: python -m optcar_core.defaults amplitude" in capsys.readouterr().err
    assert main(["amplitude", ""]) == 2 and "non-empty name" in capsys.readouterr().err
    for module in ("optcar_core.defaults", "optcar_core.reference"):  # the old entry delegates
        out = subprocess.run([sys.executable, "-m", module, "amplitude", "grass"], capture_output=True, text=True,
                             check=True)
        assert out.stdout.strip() == "15.0", module
    bad = subprocess.run([sys.executable, "-m", "optcar_core.reference", "nonsense"], capture_output=True, text=True)
    assert bad.returncode == 2 and "usage: python -m optcar_core.reference amplitude" in bad.stderr


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("tpu", "cpu:x", "", None):
        with pytest.raises(ValueError, match=r"^--device .* is not a torch device"):
            resolve_device(bad, label="--device")
    with pytest.raises(ValueError, match=r"^device 'nonsense' is not a torch device"):  # the default label
        resolve_device("nonsense")


def test_resolve_device_refuses_cuda_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    for name in ("cuda", "cuda:1"):
        with pytest.raises(ValueError, match=rf"^my flag is '{name}' but CUDA is not available here"):
            resolve_device(name, label="my flag")


def test_importing_defaults_does_not_import_torch():
    code = ("import sys\nimport optcar_core.defaults as d\nd.figure8_amplitude('road')\n"
            "heavy = sorted(m for m in ('torch', 'numpy') if m in sys.modules)\nprint(','.join(heavy) or 'none')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "none"


# --------------------------------------------------------------------------- the modules that had copies


def test_the_device_copies_delegate_to_resolve_device(monkeypatch):
    from optcar_core import train
    from optcar_core.data import generate
    from optcar_core.eval import open_loop
    from optcar_core.stack import builder

    assert builder.resolve_device is resolve_device  # moved from the builder, re-exported there
    assert open_loop.resolve_device is resolve_device and train.resolve_device is resolve_device
    # generate: the same check, restricted to the simulation's CPU and CUDA
    assert generate.resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"^device 'tpu' is not a torch device"):
        generate.resolve_device("tpu")
    with pytest.raises(ValueError, match="device must be auto, cpu, cuda or cuda:N, got 'meta'"):
        generate.resolve_device("meta")
    # train: the name check is resolve_device's; the DDP local rank stays train's
    with pytest.raises(ValueError, match=r"^--device 'tpu' is not a torch device"):
        train._resolve_device("tpu", train._Dist())
    assert train._resolve_device("cpu", train._Dist(rank=1, world=2, local_rank=1)) == torch.device("cpu")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for call in (generate.resolve_device, lambda name: train._resolve_device(name, train._Dist()),
                 lambda name: open_loop.evaluate_models({"m": None}, None, device=name)):
        with pytest.raises(ValueError, match="'cuda' but CUDA is not available here"):
            call("cuda")

    current = []  # as if on a CUDA host: which GPU each process makes current
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_device", current.append)
    assert train._resolve_device("cuda", train._Dist(rank=3, world=4, local_rank=1)) == torch.device("cuda", 1)
    assert train._resolve_device("auto", train._Dist(rank=2, world=4, local_rank=2)) == torch.device("cuda", 2)
    assert train._resolve_device("cuda:0", train._Dist(rank=2, world=4, local_rank=2)) == torch.device("cuda", 0)
    assert train._resolve_device("cuda", train._Dist()) == torch.device("cuda")
    assert current == [torch.device("cuda", 1), torch.device("cuda", 2), torch.device("cuda", 0), torch.device("cuda")]
