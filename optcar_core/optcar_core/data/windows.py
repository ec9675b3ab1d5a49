"""History + horizon windows cut on the fly from a corpus, as training samples for the FKD model.

Names used throughout (docs/data.md draws the indexing):

- ``M`` (``history``) and ``N`` (``horizon``): history and future lengths in steps (250 and 50).
- A window starting at index ``i`` of a trajectory has current time ``t = i + M`` and reads
  ``states[i : i + M + N + 1]`` and ``actions[i : i + M + N]`` (paper, Eq. fkd):

      history states   s_{t-M} .. s_{t-1}    (M)      history actions  a_{t-M} .. a_{t-1}   (M)
      current state    s_t                   (1)      future actions   a_t .. a_{t+N-1}     (N)
      future states    s_{t+1} .. s_{t+N}    (N)

  where ``a_k`` is applied between ``s_k`` and ``s_{k+1}``. A trajectory of ``L`` valid states
  (``Corpus.lengths()``; ``L = T`` unless it was written shorter) holds
  ``c = floor((L - (M + N + 1)) / stride) + 1`` windows (none if ``L < M + N + 1``), with starts
  ``0, stride, 2 stride, ...``, so no window reaches the padding past ``L``. With ``C_j`` the
  cumulative count of the index's trajectories before the ``j``-th, a flat window index ``f`` is
  window ``f - C_j`` of the ``j``-th trajectory, ``j`` the last with ``C_j <= f`` (a binary search;
  ``f div c``, ``f mod c`` when every trajectory has ``L = T``).
- Targets: the body-frame SE(3) increments ``(dp_k, dq_k)``, ``k = 1 .. N``, of the poses
  ``[s_t, s_{t+1}, ..., s_{t+N}]`` (``geometry.increments``). ``dq`` is sign-canonicalised to a
  non-negative real part: ``q`` and ``-q`` are one rotation, and a stored trajectory may flip sign
  between steps (a wrapped yaw does), which would otherwise give a target near ``-identity``.
"""

from __future__ import annotations

import math
import queue
import threading
from typing import Any, Iterator, NamedTuple

import numpy as np
import torch

from ..defaults import HISTORY, HORIZON  # M and N, kept under these names for importers
from ..geometry import increments
from ..state import POS, QUAT
from .store import Corpus

__all__ = [
    "HISTORY",
    "HORIZON",
    "Window",
    "WindowIndex",
    "WindowSampler",
    "ResidentCorpus",
    "ResidentWindowSampler",
    "make_windows",
    "window_targets",
]


class Window(NamedTuple):
    """A batch of ``B`` windows, all torch tensors on one device; states are world-frame."""

    history_states: torch.Tensor  # (B, M, 13)  s_{t-M} .. s_{t-1}
    history_actions: torch.Tensor  # (B, M, 2)  a_{t-M} .. a_{t-1}
    current_state: torch.Tensor  # (B, 13)  s_t
    future_actions: torch.Tensor  # (B, N, 2)  a_t .. a_{t+N-1}
    future_states: torch.Tensor  # (B, N, 13)  s_{t+1} .. s_{t+N}
    target_dp: torch.Tensor  # (B, N, 3)  body-frame position increments
    target_dq: torch.Tensor  # (B, N, 4)  body-frame rotation increments, real part >= 0
    trajectory: torch.Tensor  # (B,) int64  corpus trajectory of each window
    start: torch.Tensor  # (B,) int64  its start index i (t = i + M)

    def to(self, device: str | torch.device, *, non_blocking: bool = False) -> Window:
        return Window(*(x.to(device, non_blocking=non_blocking) for x in self))


class WindowIndex:
    """The windows of a set of trajectories, numbered ``0 .. len - 1`` without listing them.

    ``trajectories`` (default: all) are corpus trajectory numbers; they are kept sorted and
    unique. ``index[flat]`` maps an array of flat indices to ``(traj, start)`` int64 arrays.
    ``counts[j]`` is the number of windows of ``trajectories[j]`` (fewer for a trajectory shorter
    than ``T``, possibly none); ``windows_per_trajectory`` is that of a full ``T``-state trajectory.
    """

    def __init__(
        self,
        corpus: Corpus,
        *,
        history: int = HISTORY,
        horizon: int = HORIZON,
        stride: int = 1,
        trajectories: object | None = None,
    ):
        for name, value, low in (("history", history, 1), ("horizon", horizon, 1), ("stride", stride, 1)):
            if int(value) != value or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        self.corpus = corpus
        self.history, self.horizon, self.stride = int(history), int(horizon), int(stride)
        self.span = self.history + self.horizon + 1
        steps = corpus.steps or 0
        if steps < self.span:
            raise ValueError(
                f"trajectories of corpus {corpus.path} have T = {steps} states, fewer than a window's "
                f"history + horizon + 1 = {self.span}"
            )
        self.windows_per_trajectory = (steps - self.span) // self.stride + 1
        if trajectories is None:
            traj = np.arange(corpus.n_trajectories, dtype=np.int64)
        else:
            traj = np.unique(np.asarray(trajectories, dtype=np.int64).reshape(-1))
            if traj.size and (traj[0] < 0 or traj[-1] >= corpus.n_trajectories):
                raise ValueError(f"trajectories must be in [0, {corpus.n_trajectories}) for corpus {corpus.path}")
        self.trajectories = traj
        lengths = corpus.lengths()[traj]
        self.counts = np.where(lengths >= self.span, (lengths - self.span) // self.stride + 1, 0).astype(np.int64)
        # uniform: every trajectory has the full count, so divmod maps flat indices (as before lengths existed)
        self.uniform = bool((self.counts == self.windows_per_trajectory).all())
        self.cumulative = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)  # (n + 1,)
        self._len = int(self.cumulative[-1])

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        per = (f"{self.windows_per_trajectory}" if self.uniform
               else f"<= {self.windows_per_trajectory} (variable lengths)")
        return (f"WindowIndex({len(self)} windows: {self.trajectories.size} trajectories x "
                f"{per}, history={self.history}, horizon={self.horizon}, stride={self.stride})")

    def __getitem__(self, flat: object) -> tuple[np.ndarray, np.ndarray]:
        flat = flat.cpu().numpy() if isinstance(flat, torch.Tensor) else flat
        flat = np.asarray(flat, dtype=np.int64)
        if flat.size and (flat.min() < 0 or flat.max() >= len(self)):
            raise IndexError(f"window index out of range [0, {len(self)})")
        if self.uniform:
            row, k = np.divmod(flat, self.windows_per_trajectory)
        else:
            row = np.searchsorted(self.cumulative, flat, side="right") - 1
            k = flat - self.cumulative[row]
        return self.trajectories[row], k * self.stride

    def subset(self, trajectories: object) -> WindowIndex:
        """The same windowing over other trajectories of the corpus."""
        return WindowIndex(self.corpus, history=self.history, horizon=self.horizon, stride=self.stride,
                           trajectories=trajectories)

    def split(self, val_fraction: float, seed: int = 0) -> tuple[WindowIndex, WindowIndex]:
        """Disjoint ``(train, val)`` indices by trajectory, so no window straddles the two.

        ``round(val_fraction * n)`` trajectories (at least one when ``0 < val_fraction`` and at
        least one left for training) go to validation, drawn by ``numpy.random.default_rng(seed)``:
        the same trajectories and seed always give the same split.
        """
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        n = int(self.trajectories.size)
        n_val = int(round(val_fraction * n))
        if val_fraction > 0 and n >= 2:
            n_val = min(max(n_val, 1), n - 1)
        perm = np.random.default_rng(seed).permutation(n)
        return self.subset(self.trajectories[perm[n_val:]]), self.subset(self.trajectories[perm[:n_val]])


def window_targets(current_state: torch.Tensor, future_states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dp[B, N, 3], dq[B, N, 4])``: increments of the poses ``[current, future...]``, ``Re(dq) >= 0``."""
    poses = torch.cat([current_state[:, None], future_states], 1)
    dp, dq = increments(poses[..., POS], poses[..., QUAT])
    return dp, torch.where(dq[..., 3:] < 0, -dq, dq)


def _gather(corpus: Corpus, index: WindowIndex, flat: object, *, pin_memory: bool) -> tuple[torch.Tensor, ...]:
    traj, start = index[flat]
    states, actions = corpus.gather(traj, start, index.span)
    out = (torch.from_numpy(states), torch.from_numpy(np.ascontiguousarray(actions[:, :-1])),
           torch.from_numpy(traj.reshape(-1)), torch.from_numpy(start.reshape(-1)))
    return tuple(x.pin_memory() for x in out) if pin_memory else out


def _assemble(parts: tuple[torch.Tensor, ...], m: int, device: torch.device, non_blocking: bool) -> Window:
    states, actions, traj, start = (x.to(device, non_blocking=non_blocking) for x in parts)
    current, future = states[:, m].contiguous(), states[:, m + 1:].contiguous()
    dp, dq = window_targets(current, future)
    return Window(states[:, :m].contiguous(), actions[:, :m].contiguous(), current, actions[:, m:].contiguous(),
                  future, dp, dq, traj, start)


def make_windows(corpus: Corpus, index: WindowIndex, flat_indices: object, *,
                 device: str | torch.device = "cpu") -> Window:
    """The windows ``flat_indices`` of ``index`` as one batch on ``device`` (one ``corpus.gather``)."""
    parts = _gather(corpus, index, np.asarray(flat_indices).reshape(-1), pin_memory=False)
    return _assemble(parts, index.history, torch.device(device), non_blocking=False)


def _distributed_rank_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    if rank is None or world_size is None:
        dist = torch.distributed
        initialised = dist.is_available() and dist.is_initialized()
        rank = (dist.get_rank() if initialised else 0) if rank is None else rank
        world_size = (dist.get_world_size() if initialised else 1) if world_size is None else world_size
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
    return int(rank), int(world_size)


class WindowSampler:
    """Batches of windows for one rank, reshuffled every epoch.

    Epoch ``e`` orders the windows by ``torch.randperm`` under a ``torch.Generator`` seeded with
    ``seed + e`` (or in index order with ``shuffle=False``); call ``set_epoch(e)`` before each
    epoch (as with torch's DistributedSampler; every rank must pass the same seed and epoch).
    Rank ``r`` of ``world_size`` takes the contiguous slice ``[r L, (r + 1) L)`` of that order,
    with ``L = len(index) // world_size``: the ranks' windows are disjoint, every rank gets the
    same number of batches, and the ``len(index) mod world_size`` windows at the end of the order
    (a different few each epoch) are skipped. ``rank`` and ``world_size`` default to those of an
    initialised ``torch.distributed`` process group, else 0 and 1.

    ``prefetch > 0`` gathers up to that many batches ahead in a background thread, so the reads
    from the memory maps overlap the training step; batches are the same, in the same order, as
    without it. With a CUDA ``device`` the gathered host tensors are pinned
    and copied with ``non_blocking=True``. The permutation costs 8 bytes per window per epoch.
    """

    def __init__(
        self,
        corpus: Corpus,
        index: WindowIndex,
        *,
        batch_size: int,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
        rank: int | None = None,
        world_size: int | None = None,
        device: str | torch.device = "cpu",
        prefetch: int = 0,
        pin_memory: bool | None = None,
    ):
        if int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        if int(prefetch) != prefetch or prefetch < 0:
            raise ValueError(f"prefetch must be an integer >= 0, got {prefetch!r}")
        self.corpus, self.index = corpus, index
        self.batch_size, self.shuffle, self.seed, self.drop_last = int(batch_size), shuffle, int(seed), drop_last
        self.rank, self.world_size = _distributed_rank_world(rank, world_size)
        self.device = torch.device(device)
        self.prefetch = int(prefetch)
        self.pin_memory = self.device.type == "cuda" if pin_memory is None else bool(pin_memory)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    @property
    def per_rank(self) -> int:
        """Windows this rank draws per epoch."""
        return len(self.index) // self.world_size

    def __len__(self) -> int:
        per = self.per_rank
        return per // self.batch_size if self.drop_last else math.ceil(per / self.batch_size)

    def epoch_indices(self) -> torch.Tensor:
        """This rank's flat window indices for the current epoch, in batch order (int64)."""
        n = len(self.index)
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            order = torch.randperm(n, generator=g)
        else:
            order = torch.arange(n)
        per = self.per_rank
        mine = order[self.rank * per:(self.rank + 1) * per]
        return mine[: len(self) * self.batch_size] if self.drop_last else mine

    def _batches(self) -> Iterator[np.ndarray]:
        mine = self.epoch_indices().numpy()
        for b in range(len(self)):
            yield mine[b * self.batch_size:(b + 1) * self.batch_size]

    def __iter__(self) -> Iterator[Window]:
        non_blocking = self.pin_memory and self.device.type == "cuda"
        m = self.index.history
        if self.prefetch == 0:
            for flat in self._batches():
                yield _assemble(_gather(self.corpus, self.index, flat, pin_memory=self.pin_memory),
                                m, self.device, non_blocking)
            return
        yield from (_assemble(parts, m, self.device, non_blocking) for parts in self._prefetched())

    def _prefetched(self) -> Iterator[tuple[torch.Tensor, ...]]:
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        done = object()

        def put(item: object) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def work() -> None:
            try:
                for flat in self._batches():
                    if not put(_gather(self.corpus, self.index, flat, pin_memory=self.pin_memory)):
                        return
                put(done)
            except BaseException as e:  # handed to the consumer, which re-raises it
                put(e)

        thread = threading.Thread(target=work, name="window-prefetch", daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if item is done:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            thread.join()


class ResidentCorpus:
    """Every trajectory of a corpus copied once into ``device`` memory, for a data path at GPU speed.

    ``gather`` is then one advanced-indexing kernel on the device instead of memory-map reads and a
    host-to-device copy per batch. Use it when the corpus fits: ``nbytes`` tells the cost
    (``n * T * 15 * 4`` bytes); ``fits(corpus, device)`` checks it against free device memory.
    """

    def __init__(self, corpus: Corpus, device: str | torch.device):
        self.corpus, self.device = corpus, torch.device(device)
        self.steps = corpus.steps
        n, steps = corpus.n_trajectories, corpus.steps
        self.states = torch.empty((n, steps, 13), dtype=torch.float32, device=self.device)
        self.actions = torch.empty((n, steps, 2), dtype=torch.float32, device=self.device)
        for shard in corpus.shards:  # one shard at a time through host memory
            rows = slice(shard.offset, shard.offset + shard.n)
            self.states[rows] = torch.from_numpy(np.array(shard.states))
            self.actions[rows] = torch.from_numpy(np.array(shard.actions))

    @staticmethod
    def nbytes(corpus: Corpus) -> int:
        return corpus.n_trajectories * (corpus.steps or 0) * 15 * 4

    @classmethod
    def fits(cls, corpus: Corpus, device: str | torch.device, *, fraction: float = 0.5) -> bool:
        """Whether the corpus takes at most ``fraction`` of the device's free memory (CPU: of RAM)."""
        device = torch.device(device)
        if device.type == "cuda":
            free, _ = torch.cuda.mem_get_info(device if device.index is not None else None)  # None: the current
        else:
            import os

            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        return cls.nbytes(corpus) <= fraction * free

    def gather(self, traj: torch.Tensor, start: torch.Tensor, length: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(states[B, length, 13], actions[B, length, 2])`` of ``traj[B]`` from ``start[B]`` (device tensors)."""
        steps = start[:, None] + torch.arange(length, device=start.device)
        rows = traj[:, None]
        return self.states[rows, steps], self.actions[rows, steps]


class ResidentWindowSampler(WindowSampler):
    """``WindowSampler`` over a ``ResidentCorpus``: the same windows in the same order, built on the device."""

    def __init__(self, resident: ResidentCorpus, index: WindowIndex, **kwargs: Any):
        kwargs.pop("prefetch", None)
        kwargs.pop("pin_memory", None)
        kwargs.setdefault("device", resident.device)
        super().__init__(resident.corpus, index, prefetch=0, pin_memory=False, **kwargs)
        if self.device != resident.device:
            raise ValueError(f"ResidentWindowSampler: device {self.device} differs from the corpus copy's "
                             f"{resident.device}")
        self.resident = resident
        self._trajectories = torch.as_tensor(index.trajectories, device=self.device)
        self._cumulative = torch.as_tensor(index.cumulative, device=self.device)

    def __iter__(self) -> Iterator[Window]:
        idx = self.index
        mine = self.epoch_indices().to(self.device)
        for b in range(len(self)):
            flat = mine[b * self.batch_size:(b + 1) * self.batch_size]
            if idx.uniform:
                row, k = flat // idx.windows_per_trajectory, flat % idx.windows_per_trajectory
            else:
                row = torch.searchsorted(self._cumulative, flat, right=True) - 1
                k = flat - self._cumulative[row]
            traj, start = self._trajectories[row], k * idx.stride
            states, actions = self.resident.gather(traj, start, idx.span)
            yield _assemble((states, actions[:, :-1], traj, start), idx.history, self.device, False)
