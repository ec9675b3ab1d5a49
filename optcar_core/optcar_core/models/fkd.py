r"""The forward-kinodynamic (FKD) models: OptCar, an AnyCar-style baseline, a no-context ablation and IKD.

Read top to bottom: configuration, the frame-invariant input features, normalisation, the transformer
building blocks, the models, and ``build_model``.

Names (paper, sections 4.1 and 5, appendix A):

- ``M`` history steps, ``N`` horizon steps, ``d`` model width, ``dt`` step length (0.02 s).
- ``s_t`` the current 13-D state (``optcar_core.state``), ``s_{t-M:t-1}`` and ``a_{t-M:t-1}`` the
  history of states and of the actions applied in them, ``a_{t:t+N-1}`` the candidate future actions.
- ``c`` the context vector: the encoder's output for a learnable ``[CTX]`` token prepended to the
  history tokens (``[c; M~] = Enc([CTX]; M)``). It is the only way history reaches the OptCar decoder.
- FiLM: ``D~ = gamma(c) * D + beta(c)``, with ``gamma, beta: R^d -> R^d`` affine maps whose weights
  start at zero and whose biases start at 1 and 0, so at initialisation FiLM is exactly the identity.
- Outputs are body-frame increments ``dp_k`` (3) and unit ``dq_k`` (4), ``k = 1..N``, integrated from
  the current pose taken as the origin (geometry's Eq. euler) to ``positions`` and ``quaternions``.

Frame invariance: every input is expressed relative to the current pose (``state_relative_to``).
History poses become positions in the current body frame and orientations as the first two columns
of ``R(q_t^-1 ⊗ q)`` (a continuous encoding that ``q ~ -q`` does not change); velocities are already
in the body frame. The current state contributes its body velocities and the gravity direction in
the body frame, ``R(q_t)^T [0, 0, -1]``. So predictions in the current frame do not change when the
world is translated or rotated about z (gravity is physical, so a roll or pitch of the world does
change them).

The architectures (``FKDConfig.arch``):

- ``optcar``: history tokens = state embedding + action embedding + learned positions (the per-step
  streams and positions are summed, the usual transformer form of the paper's "concatenated"), a
  learnable ``[CTX]`` prepended, a bidirectional pre-norm encoder; the causal pre-norm decoder reads
  future-action tokens + the current-state embedding (added to every token) + learned positions,
  and every block is FiLM-conditioned on ``c``, after self-attention and after the whole block. The
  head maps each step to ``y = [dp, dq_xyz, dq_w - 1]`` (``increment_targets``), so a zero output
  is no motion and ``dq = normalise(y[3:] + q_id)`` starts near the identity.
- ``anycar``: the same encoder without ``[CTX]``; decoder blocks cross-attend to all encoder tokens.
  Its "context" is those tokens, shape ``(B, M, d)``. No FiLM.
- ``nocontext``: the decoder sees only the current state and the future actions. ``encode`` returns
  ``None`` and ``rollout`` takes ``c=None``.
- ``ikd`` (appendix D): the OptCar encoder and FiLM decoder, but the decoder consumes desired future
  states ``(B, N, 13)`` and emits actions ``(B, N, 2)``. Its decoder is bidirectional: a command
  shows only in the states after it (after the plant's delay), so each command must see the whole
  desired future. A new IKD's encoder reads the history's states, not its commands
  (``FKDConfig.for_arch``; ``history_actions``), so that it cannot copy the last command.

For MPPI, ``encode`` runs once on a batch-1 history and ``rollout`` on ``K`` action sequences: the
context of batch 1 broadcasts over ``K`` (FiLM's ``gamma`` and ``beta`` are computed once, shape
``(1, 1, d)``; AnyCar's ``K`` query sequences are folded into one against the single history), so
the history is never copied ``K`` times.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..defaults import DT, HISTORY, HORIZON
from ..geometry import compose, integrate, quat_normalize, quat_to_matrix, state_relative_to
from ..state import ANG_VEL, LIN_VEL, POS, QUAT, STATE_DIM

__all__ = [
    "ARCHS",
    "FKDConfig",
    "STREAMS",
    "Stats",
    "Normalisation",
    "Prediction",
    "Context",
    "pose_features",
    "current_state_features",
    "increment_targets",
    "compute_normalisation",
    "KinodynamicModel",
    "FKD",
    "IKD",
    "to_world",
    "build_model",
    "parameter_count",
]

ARCHS: tuple[str, ...] = ("optcar", "anycar", "nocontext", "ikd")
ACTION_DIM = 2

Context = Tensor | None  # (B, d) for optcar/ikd, (B, M, d) for anycar, None for nocontext


# --- configuration ------------------------------------------------------------------------------


@dataclass(frozen=True)
class FKDConfig:
    """Sizes of a model; round-trips through ``config.record_to_mapping`` / ``record_from_mapping``."""

    arch: str = "optcar"
    d_model: int = 64
    history: int = HISTORY  # M: the most history steps the model takes
    horizon: int = HORIZON  # N: the most future steps the model predicts
    encoder_layers: int = 2
    decoder_layers: int = 2
    heads: int = 4
    ff: int = 256
    dropout: float = 0.0
    dt: float = DT
    # Whether the encoder reads the history's commands. ``for_arch`` turns it off for the IKD: a
    # driver's commands are smooth, so the last one predicts the next to within a few cm/s, and an
    # inverse model that reads it copies it instead of reading the desired states (halving the
    # history's wheel-speed commands halved a trained IKD's output for the same desired states). In
    # closed loop it then repeats its own commands, and lags the reference speed. The forward models
    # predict states, not commands, and keep them (they carry how the car answers its commands).
    history_actions: bool = True

    @classmethod
    def for_arch(cls, arch: str, **sizes: Any) -> "FKDConfig":
        """The config of a new model of ``arch`` (``sizes``: any other field)."""
        return cls(arch=arch, **{"history_actions": arch != "ikd", **sizes})

    def __post_init__(self) -> None:
        if not isinstance(self.history_actions, bool):
            raise ValueError(f"FKDConfig.history_actions must be true or false, got {self.history_actions!r}")
        if self.arch not in ARCHS:
            raise ValueError(f"FKDConfig.arch must be one of {', '.join(ARCHS)}, got {self.arch!r}")
        for name in ("d_model", "history", "horizon", "encoder_layers", "decoder_layers", "heads", "ff"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FKDConfig.{name} must be a positive integer, got {value!r}")
        if self.d_model % self.heads:
            raise ValueError(f"FKDConfig.d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise ValueError(f"FKDConfig.dropout must be in [0, 1), got {self.dropout!r}")
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"FKDConfig.dt must be a positive number of seconds, got {self.dt!r}")


# --- frame-invariant input features -------------------------------------------------------------


def pose_features(states: Tensor, current_state: Tensor) -> Tensor:
    """Features ``(..., T, 15)`` of states ``(..., T, 13)`` relative to ``current_state (..., 13)``.

    ``[position in the current body frame (3), first two columns of R(q_t^-1 ⊗ q) (6), body linear
    velocity (3), body angular velocity (3)]``.
    """
    states = torch.cat([states[..., POS], quat_normalize(states[..., QUAT]), states[..., QUAT.stop:]], -1)
    ref = torch.cat([current_state[..., POS], quat_normalize(current_state[..., QUAT])], -1)
    rel = state_relative_to(states, torch.cat([ref, current_state[..., QUAT.stop:]], -1)[..., None, :])
    rot = quat_to_matrix(rel[..., QUAT])
    return torch.cat([rel[..., POS], rot[..., :, 0], rot[..., :, 1], rel[..., LIN_VEL], rel[..., ANG_VEL]], -1)


def current_state_features(current_state: Tensor) -> Tensor:
    """Features ``(..., 9)``: body linear and angular velocity and ``R(q)^T [0, 0, -1]`` (gravity)."""
    rot = quat_to_matrix(quat_normalize(current_state[..., QUAT]))
    # (R^T e_z)_i = R_{z,i}: the third row of R.
    return torch.cat([current_state[..., LIN_VEL], current_state[..., ANG_VEL], -rot[..., 2, :]], -1)


def increment_targets(dp: Tensor, dq: Tensor) -> Tensor:
    """The head's target space ``(..., N, 7)``: ``[dp, dq - q_id]`` with ``dq`` taken with ``w >= 0``.

    The head emits ``y`` in this space (after de-normalisation); ``dq = normalise(y[3:] + q_id)``.
    """
    dq = torch.where(dq[..., 3:] < 0, -dq, dq)
    return torch.cat([dp, dq[..., :3], dq[..., 3:] - 1.0], -1)


# --- normalisation ------------------------------------------------------------------------------

# Feature widths of every stream whose mean and std the model holds as buffers. ``increment`` is the
# FKD head's output space (``increment_targets``); IKD de-normalises its actions with ``future_action``.
STREAMS: dict[str, int] = {
    "history_state": 15,
    "history_action": ACTION_DIM,
    "current_state": 9,
    "future_action": ACTION_DIM,
    "future_state": 15,
    "increment": 7,
}


class Stats(NamedTuple):
    mean: Tensor
    std: Tensor


class Normalisation(NamedTuple):
    """Per-stream feature statistics (see ``STREAMS``); inputs are fed as ``(x - mean) / std``."""

    history_state: Stats
    history_action: Stats
    current_state: Stats
    future_action: Stats
    future_state: Stats
    increment: Stats

    @classmethod
    def identity(cls) -> Normalisation:
        return cls(**{name: Stats(torch.zeros(width), torch.ones(width)) for name, width in STREAMS.items()})


def _stats(x: Tensor, floor: float) -> Stats:
    flat = x.detach().reshape(-1, x.shape[-1]).double()
    mean = flat.mean(0)
    std = flat.std(0, correction=0).clamp(min=floor)
    return Stats(mean.float().cpu(), std.float().cpu())


def compute_normalisation(
    history_states: Tensor,
    history_actions: Tensor,
    current_state: Tensor,
    future_actions: Tensor,
    true_dp: Tensor | None = None,
    true_dq: Tensor | None = None,
    *,
    future_states: Tensor | None = None,
    min_std: float = 1e-2,
    min_output_std: float = 1e-4,
) -> Normalisation:
    """Feature statistics of a batch of training windows (the same tensors as ``forward``).

    FKD: pass the target increments ``true_dp (B, N, 3)`` and ``true_dq (B, N, 4)``. IKD: pass the
    desired ``future_states (B, N, 13)``; ``future_actions`` are then its targets. A stream that is
    not given keeps the identity. Standard deviations are floored (``min_std`` for inputs, so that a
    feature that is constant in the data, such as z on flat ground, is not blown up later;
    ``min_output_std`` for the increments). Pass a random subsample of a large data set.
    """
    stats = Normalisation.identity()._asdict()
    stats["history_state"] = _stats(pose_features(history_states, current_state), min_std)
    stats["history_action"] = _stats(history_actions, min_std)
    stats["current_state"] = _stats(current_state_features(current_state), min_std)
    stats["future_action"] = _stats(future_actions, min_std)
    if future_states is not None:
        stats["future_state"] = _stats(pose_features(future_states, current_state), min_std)
    if (true_dp is None) != (true_dq is None):
        raise ValueError("compute_normalisation: pass both true_dp and true_dq, or neither")
    if true_dp is not None:
        assert true_dq is not None  # both or neither, checked above
        stats["increment"] = _stats(increment_targets(true_dp, true_dq), min_output_std)
    return Normalisation(**stats)


# --- building blocks ----------------------------------------------------------------------------


class Embedding(nn.Module):
    """Per-stream MLP: ``Linear(in, d) -> GELU -> Linear(d, d)``."""

    def __init__(self, in_dim: int, d: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, d), nn.GELU(), nn.Linear(d, d))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class Attention(nn.Module):
    """Multi-head attention of ``x (B, T, d)`` to ``memory (Bm, S, d)`` (itself when ``memory`` is None)."""

    def __init__(self, config: FKDConfig, *, causal: bool):
        super().__init__()
        d = config.d_model
        self.heads, self.causal, self.dropout = config.heads, causal, config.dropout
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.proj = nn.Linear(d, d)

    def _split(self, x: Tensor) -> Tensor:  # (B, T, d) -> (B, heads, T, d / heads)
        return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)

    def forward(self, x: Tensor, memory: Tensor | None = None) -> Tensor:
        batch, steps, d = x.shape
        # One history for many query sequences (MPPI): with no mask, attending K sequences of N
        # queries is attending one sequence of K*N queries, so the memory is never copied K times.
        fold = memory is not None and memory.shape[0] == 1 and batch > 1
        if fold:
            x = x.reshape(1, batch * steps, d)
        if memory is None:  # self-attention: q, k and v from one product over the stacked weights
            # (one GEMM launch instead of two; with frozen weights the stacking is folded away)
            q, k, v = F.linear(x, torch.cat([self.q.weight, self.kv.weight]),
                               torch.cat([self.q.bias, self.kv.bias])).chunk(3, -1)
        else:
            q, (k, v) = self.q(x), self.kv(memory).chunk(2, -1)
        q, k, v = self._split(q), self._split(k), self._split(v)
        if q.device.type == "cpu":
            # The CPU's flash kernel reads strided heads slowly, so contiguous heads make whole
            # OptCar-MPPI steps a few per cent faster. On CUDA the kernels take strided heads as they are.
            q, k, v = q.contiguous(), k.contiguous(), v.contiguous()
        y = F.scaled_dot_product_attention(
            q, k, v,
            dropout_p=self.dropout if self.training else 0.0, is_causal=self.causal,
        )
        y = self.proj(y.transpose(1, 2).flatten(-2))
        return y.reshape(batch, steps, d) if fold else y


class FeedForward(nn.Module):
    def __init__(self, config: FKDConfig):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(config.d_model, config.ff), nn.GELU(),
                                 nn.Linear(config.ff, config.d_model), nn.Dropout(config.dropout))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class FiLM(nn.Module):
    """``gamma(c), beta(c)`` of shape ``(B, 1, d)`` from ``c (B, d)``; exactly ``(1, 0)`` at init."""

    def __init__(self, d: int):
        super().__init__()
        self.gamma = nn.Linear(d, d)
        self.beta = nn.Linear(d, d)
        self.reset_identity()

    def reset_identity(self) -> None:
        for layer, bias in ((self.gamma, 1.0), (self.beta, 0.0)):
            nn.init.zeros_(layer.weight)
            nn.init.constant_(layer.bias, bias)

    def forward(self, c: Tensor) -> tuple[Tensor, Tensor]:
        return self.gamma(c)[:, None, :], self.beta(c)[:, None, :]


class EncoderBlock(nn.Module):
    """Pre-norm bidirectional transformer block."""

    def __init__(self, config: FKDConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(config.d_model)
        self.attn = Attention(config, causal=False)
        self.ln2 = nn.LayerNorm(config.d_model)
        self.mlp = FeedForward(config)

    def forward(self, h: Tensor) -> Tensor:
        h = h + self.attn(self.ln1(h))
        return h + self.mlp(self.ln2(h))


class DecoderBlock(nn.Module):
    """Pre-norm block, conditioned by FiLM (``"film"``), by cross-attention (``"cross"``) or not.

    Causal for the forward models (action ``k`` moves only the states after it), bidirectional for
    IKD (``causal=False``). FiLM is applied after self-attention and after the whole block (appendix
    A). A block without conditioning has exactly the FiLM block's other parameters, under the same names.
    """

    def __init__(self, config: FKDConfig, conditioning: str | None, *, causal: bool = True):
        super().__init__()
        d = config.d_model
        self.ln1 = nn.LayerNorm(d)
        self.attn = Attention(config, causal=causal)
        self.film1 = FiLM(d) if conditioning == "film" else None
        self.ln_cross = nn.LayerNorm(d) if conditioning == "cross" else None
        self.cross = Attention(config, causal=False) if conditioning == "cross" else None
        self.ln2 = nn.LayerNorm(d)
        self.mlp = FeedForward(config)
        self.film2 = FiLM(d) if conditioning == "film" else None

    def forward(self, h: Tensor, context: Context, film: tuple[Tensor, ...] | None = None) -> Tensor:
        """``film``: this block's ``(gamma1, beta1, gamma2, beta2)``, each ``(B, 1, d)``, if already computed
        (``film_parameters``); by default the block's FiLM layers compute them from ``context``."""
        if self.film1 is not None and film is None:
            assert self.film2 is not None  # made with film1
            film = (*self.film1(context), *self.film2(context))
        h = h + self.attn(self.ln1(h))
        if film is not None:
            h = film[0] * h + film[1]
        if self.cross is not None:
            assert self.ln_cross is not None  # made with cross
            h = h + self.cross(self.ln_cross(h), context)
        h = h + self.mlp(self.ln2(h))
        if film is not None:
            h = film[2] * h + film[3]
        return h


# --- models -------------------------------------------------------------------------------------


class Prediction(NamedTuple):
    """FKD output for ``k = 1..N``; ``positions``/``quaternions`` are in the current body frame."""

    dp: Tensor  # (B, N, 3) body-frame position increments
    dq: Tensor  # (B, N, 4) unit body-frame rotation increments
    positions: Tensor  # (B, N, 3) integrated from the origin (the current pose itself is left out)
    quaternions: Tensor  # (B, N, 4) integrated from the identity


def _check(x: Tensor, name: str, dims: int, last: int) -> None:
    if not isinstance(x, Tensor) or x.ndim != dims or x.shape[-1] != last:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        layout = ("B", "T", str(last)) if dims == 3 else ("B", str(last))
        raise ValueError(f"{name} must be a tensor of shape ({', '.join(layout)}), got {shape}")


def _batch(sizes: dict[str, int]) -> int:
    """The common batch size of inputs that must each have it or 1 (then they broadcast)."""
    batch = max(sizes.values())
    bad = {name: size for name, size in sizes.items() if size not in (1, batch)}
    if bad:
        raise ValueError(f"batch sizes must match or be 1, got {sizes}")
    return batch


class KinodynamicModel(nn.Module):
    """What every arch shares: the config, normalisation buffers, input embeddings and the encoder."""

    def __init__(self, config: FKDConfig):
        super().__init__()
        self.config = config
        d = config.d_model
        for name, width in STREAMS.items():
            self.register_buffer(f"norm_{name}_mean", torch.zeros(width))
            self.register_buffer(f"norm_{name}_std", torch.ones(width))
        self.has_history = config.arch != "nocontext"
        self.summary = config.arch in ("optcar", "ikd")  # [CTX] token and FiLM
        if self.has_history:
            self.embed_history_state = Embedding(STREAMS["history_state"], d)
            if config.history_actions:
                self.embed_history_action = Embedding(STREAMS["history_action"], d)
            self.history_pos = nn.Parameter(torch.zeros(config.history, d))
            if self.summary:
                self.ctx_token = nn.Parameter(torch.zeros(d))
            self.encoder = nn.ModuleList(EncoderBlock(config) for _ in range(config.encoder_layers))
            self.encoder_norm = nn.LayerNorm(d)
        self.embed_current_state = Embedding(STREAMS["current_state"], d)
        self.future_pos = nn.Parameter(torch.zeros(config.horizon, d))
        conditioning = "film" if self.summary else "cross" if self.has_history else None
        # An inverse model reads its future bidirectionally: with the plant's transport delay and lags,
        # the command a_k first shows in s_{k+1+delay}, so a causal IKD decoder, whose a_0 sees only
        # s_1, can only repeat the last command (it cannot accelerate the car in closed loop).
        causal = config.arch != "ikd"
        self.decoder = nn.ModuleList(DecoderBlock(config, conditioning, causal=causal)
                                     for _ in range(config.decoder_layers))
        self.decoder_norm = nn.LayerNorm(d)

    def _init_weights(self) -> None:
        """GPT-style init (normal 0.02, zero biases); FiLM starts as the exact identity."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
        for param in (getattr(self, "history_pos", None), self.future_pos, getattr(self, "ctx_token", None)):
            if param is not None:
                nn.init.normal_(param, std=0.02)
        for module in self.modules():
            if isinstance(module, FiLM):
                module.reset_identity()

    # normalisation

    def _normalise(self, x: Tensor, stream: str) -> Tensor:
        return (x - getattr(self, f"norm_{stream}_mean")) / getattr(self, f"norm_{stream}_std")

    def _denormalise(self, y: Tensor, stream: str) -> Tensor:
        return getattr(self, f"norm_{stream}_mean") + getattr(self, f"norm_{stream}_std") * y

    def normalisation(self) -> Normalisation:
        return Normalisation(**{name: Stats(getattr(self, f"norm_{name}_mean").clone(),
                                            getattr(self, f"norm_{name}_std").clone()) for name in STREAMS})

    @torch.no_grad()
    def set_normalisation(self, stats: Normalisation) -> None:
        """Copy ``stats`` (e.g. from ``compute_normalisation``) into the model's buffers."""
        for name, width in STREAMS.items():
            mean, std = getattr(stats, name)
            for kind, value in (("mean", mean), ("std", std)):
                value = torch.as_tensor(value)
                if value.shape != (width,):
                    raise ValueError(f"normalisation {name}.{kind} must have shape ({width},), "
                                     f"got {tuple(value.shape)}")
                if kind == "std" and not bool((value > 0).all()):
                    raise ValueError(f"normalisation {name}.std must be positive")
                getattr(self, f"norm_{name}_{kind}").copy_(value)

    # history -> context

    def encode(self, history_states: Tensor, history_actions: Tensor, current_state: Tensor) -> Context:
        """Context from ``history_states (B, M', 13)``, ``history_actions (B, M', 2)`` (``M' <= M``,
        oldest first, the action applied in each state) and ``current_state (B, 13)``.

        ``(B, d)`` for optcar and ikd, the encoder tokens ``(B, M', d)`` for anycar, ``None`` for nocontext.
        """
        _check(history_states, "history_states", 3, STATE_DIM)
        _check(history_actions, "history_actions", 3, ACTION_DIM)
        _check(current_state, "current_state", 2, STATE_DIM)
        if not self.has_history:
            return None
        batch, steps, _ = history_states.shape
        if history_actions.shape[:2] != (batch, steps) or current_state.shape[0] != batch:
            raise ValueError(f"history_states {tuple(history_states.shape)}, history_actions "
                             f"{tuple(history_actions.shape)} and current_state {tuple(current_state.shape)} "
                             "must share the batch size and the number of history steps")
        if steps > self.config.history:
            raise ValueError(f"history has {steps} steps, more than the model's history={self.config.history}")
        states = self._normalise(pose_features(history_states, current_state), "history_state")
        # Positions are aligned with the most recent step, so a shorter history uses the last ones.
        h = self.embed_history_state(states) + self.history_pos[-steps:]
        if self.config.history_actions:
            h = h + self.embed_history_action(self._normalise(history_actions, "history_action"))
        if self.summary:
            h = torch.cat([self.ctx_token.expand(batch, 1, -1), h], 1)
        for block in self.encoder:
            h = block(h)
        h = self.encoder_norm(h)
        return h[:, 0] if self.summary else h

    # context + future -> decoder features

    def _decode(self, current_state: Tensor, future_tokens: Tensor, c: Context) -> Tensor:
        """Decoder output ``(B, N', d)`` for embedded future inputs ``(Bf, N', d)``; batches broadcast."""
        _check(current_state, "current_state", 2, STATE_DIM)
        sizes = {"current_state": current_state.shape[0], "future": future_tokens.shape[0]}
        if self.has_history:
            if c is None or c.ndim != (2 if self.summary else 3) or c.shape[-1] != self.config.d_model:
                want = "(B, d)" if self.summary else "(B, M, d)"
                got = None if c is None else tuple(c.shape)
                raise ValueError(f"context c must have shape {want} from encode() for arch "
                                 f"{self.config.arch!r}, got {got}")
            sizes["c"] = c.shape[0]
        elif c is not None:
            raise ValueError("arch 'nocontext' takes no context: pass c=None (encode returns None)")
        batch = _batch(sizes)
        steps = future_tokens.shape[1]
        if steps > self.config.horizon:
            raise ValueError(f"{steps} future steps, more than the model's horizon={self.config.horizon}")
        current = self.embed_current_state(self._normalise(current_state_features(current_state), "current_state"))
        h = future_tokens + self.future_pos[:steps] + current[:, None, :]
        if not self.summary and self.has_history and h.shape[0] != batch:
            h = h.expand(batch, -1, -1)  # one action sequence for many histories (cheap: N tokens)
        films: list[tuple[Tensor, ...]] | list[None]
        if self.summary:
            assert c is not None  # checked above: a summary model has a context
            films = self.film_parameters(c)
        else:
            films = [None] * len(self.decoder)
        for block, film in zip(self.decoder, films):
            h = block(h, c, film)
        return self.decoder_norm(h)

    def film_parameters(self, c: Tensor) -> list[tuple[Tensor, ...]]:
        """Every decoder block's ``(gamma1, beta1, gamma2, beta2)`` ``(B, 1, d)`` from ``c (B, d)``, as one
        matrix product over the blocks' stacked FiLM weights: one small GEMM instead of four per block
        (each a separate kernel launch in an MPPI step). The parameters stay the blocks' own."""
        blocks = typing.cast("list[DecoderBlock]", self.decoder)  # an nn.ModuleList of them
        # a FiLM-conditioned model: every block has both
        films = typing.cast("list[FiLM]", [film for block in blocks for film in (block.film1, block.film2)])
        layers = [layer for film in films for layer in (film.gamma, film.beta)]
        out = F.linear(c, torch.cat([layer.weight for layer in layers]), torch.cat([layer.bias for layer in layers]))
        out = out.unflatten(-1, (len(self.decoder), 4, self.config.d_model))[:, :, :, None, :]
        return [tuple(out[:, i, j] for j in range(4)) for i in range(len(self.decoder))]


class FKD(KinodynamicModel):
    """Forward model (optcar, anycar, nocontext): future actions -> future body-frame increments."""

    def __init__(self, config: FKDConfig):
        if config.arch == "ikd":
            raise ValueError("FKD takes arch optcar, anycar or nocontext; use IKD for arch 'ikd'")
        super().__init__(config)
        self.embed_future_action = Embedding(STREAMS["future_action"], config.d_model)
        self.head = nn.Linear(config.d_model, STREAMS["increment"])
        self._init_weights()

    def rollout(self, current_state: Tensor, future_actions: Tensor, c: Context) -> Prediction:
        """Predicted increments and trajectory for ``future_actions (K, N', 2)``, ``N' <= N``.

        ``current_state (Bs, 13)`` and ``c`` (from ``encode``, batch ``Bc``) broadcast: each batch
        size is ``K`` or 1. For MPPI pass one state, one context and K action sequences.
        """
        _check(future_actions, "future_actions", 3, ACTION_DIM)
        tokens = self.embed_future_action(self._normalise(future_actions, "future_action"))
        y = self._denormalise(self.head(self._decode(current_state, tokens, c)), "increment")
        dp = y[..., :3]
        dq = quat_normalize(torch.cat([y[..., 3:6], y[..., 6:7] + 1.0], -1))
        positions, quaternions = integrate(dp, dq)
        return Prediction(dp, dq, positions[..., 1:, :], quaternions[..., 1:, :])

    def forward(self, history_states: Tensor, history_actions: Tensor, current_state: Tensor,
                future_actions: Tensor) -> Prediction:
        return self.rollout(current_state, future_actions, self.encode(history_states, history_actions, current_state))


class IKD(KinodynamicModel):
    """Inverse model (appendix D): desired future states -> the actions that realise them."""

    def __init__(self, config: FKDConfig):
        if config.arch != "ikd":
            raise ValueError(f"IKD takes arch 'ikd', got {config.arch!r}")
        super().__init__(config)
        self.embed_future_state = Embedding(STREAMS["future_state"], config.d_model)
        self.head = nn.Linear(config.d_model, ACTION_DIM)
        self._init_weights()

    def rollout(self, current_state: Tensor, desired_states: Tensor, c: Context) -> Tensor:
        """Actions ``(B, N', 2)`` for ``desired_states (B, N', 13)`` (world frame, like ``current_state``)."""
        _check(desired_states, "desired_states", 3, STATE_DIM)
        _check(current_state, "current_state", 2, STATE_DIM)
        _batch({"current_state": current_state.shape[0], "desired_states": desired_states.shape[0]})
        features = pose_features(desired_states, current_state)
        tokens = self.embed_future_state(self._normalise(features, "future_state"))
        return self._denormalise(self.head(self._decode(current_state, tokens, c)), "future_action")

    def forward(self, history_states: Tensor, history_actions: Tensor, current_state: Tensor,
                desired_states: Tensor) -> Tensor:
        return self.rollout(current_state, desired_states, self.encode(history_states, history_actions, current_state))


def to_world(prediction: Prediction, current_state: Tensor) -> tuple[Tensor, Tensor]:
    """World-frame ``(positions (B, N, 3), quaternions (B, N, 4))`` of a prediction made at
    ``current_state (B, 13)``."""
    return compose(prediction.positions, prediction.quaternions,
                   current_state[..., None, POS], quat_normalize(current_state[..., None, QUAT]))


def build_model(config: FKDConfig) -> KinodynamicModel:
    """A freshly initialised model of ``config.arch``."""
    return IKD(config) if config.arch == "ikd" else FKD(config)


def parameter_count(model: nn.Module) -> int:
    """Number of parameters (normalisation buffers not included)."""
    return sum(p.numel() for p in model.parameters())
