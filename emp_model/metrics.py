"""Single-agent forecasting metrics as the Argoverse 2 benchmark defines them, batched in torch.

Per scenario, with the K predicted modes sorted by score (descending, stable on ties) and the top k kept:

- ``minFDE_k``: the smallest endpoint L2 error among the k modes.
- ``minADE_k``: the ADE of the mode with the smallest endpoint error (the AV2 / AV1 leaderboard rule:
  "both min_fde and min_ade correspond to the trajectory which has minimum fde"). The published EMP code
  instead takes the smallest ADE over the k modes independently; that value is reported as well, as
  ``minADE{k}_emp`` (identical for k = 1).
- ``MR_k``: 1 if every one of the k endpoints is farther than the threshold (2.0 m, strict ``>``: exactly
  2.0 m is a hit, as in ``compute_is_missed_prediction``).
- ``brier-minFDE_k``: ``FDE_best + (1 - p_best)**2`` where best is the min-FDE mode and ``p`` are the
  probabilities of the k kept modes (softmax of their logits, i.e. renormalised over the top k; for K = k
  this is plain ``softmax(pi)``, which is what EMP's ``brierMinFDE`` does).

Everything is computed in float64 so that the values agree with av2's numpy functions to ~1e-12.

`MetricAccumulator` keeps sums and counts (optionally per object type), so an epoch's value is the exact
mean over scenarios. The published code logs per-batch means with ``batch_size=1`` and so reports the mean
of batch means, which differs when the last batch is smaller (or batches differ in size across ranks);
this module does not reproduce that.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import torch

from emp_data.schema import ObjectType

MISS_THRESHOLD_M = 2.0
DEFAULT_KS: tuple[int, ...] = (1, 6)


def sort_modes(y_hat: torch.Tensor, pi: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Modes sorted by score, descending (stable: ties keep their order), top k: [B,k,F,2], [B,k]."""
    if y_hat.ndim != 4 or y_hat.shape[-1] != 2:
        raise ValueError(f"y_hat must be [B, K, F, 2], got {tuple(y_hat.shape)}")
    if pi.shape != y_hat.shape[:2]:
        raise ValueError(f"pi must be [B, K] = {tuple(y_hat.shape[:2])}, got {tuple(pi.shape)}")
    if not 1 <= k <= y_hat.shape[1]:
        raise ValueError(f"k={k} must be between 1 and the number of modes {y_hat.shape[1]}")
    order = torch.sort(pi, dim=1, descending=True, stable=True).indices[:, :k]
    idx = order[:, :, None, None].expand(-1, -1, y_hat.shape[2], 2)
    return torch.gather(y_hat, 1, idx), torch.gather(pi, 1, order)


def _errors(y_hat_k: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ADE and FDE of every kept mode, [B, k] each, in float64."""
    if y.ndim != 3 or y.shape[0] != y_hat_k.shape[0] or y.shape[1:] != y_hat_k.shape[2:]:
        raise ValueError(f"y must be [B, F, 2] matching y_hat {tuple(y_hat_k.shape)}, got {tuple(y.shape)}")
    dist = torch.linalg.vector_norm(y_hat_k.double() - y.double()[:, None], dim=-1)  # [B, k, F]
    return dist.mean(-1), dist[..., -1]


def _probabilities(scores_k: torch.Tensor, scores: str) -> torch.Tensor:
    s = scores_k.double()
    if scores == "logits":
        return torch.softmax(s, dim=-1)
    if scores == "probs":
        if (s < 0).any() or (s > 1).any():
            raise ValueError("probabilities must lie in [0, 1] (av2 refuses them otherwise)")
        return s / s.sum(-1, keepdim=True)
    raise ValueError(f"scores must be 'logits' or 'probs', got {scores!r}")


def scenario_metrics(
    y_hat: torch.Tensor,
    pi: torch.Tensor,
    y: torch.Tensor,
    ks: Sequence[int] = DEFAULT_KS,
    miss_threshold: float = MISS_THRESHOLD_M,
    scores: str = "logits",
) -> dict[str, torch.Tensor]:
    """Per-scenario metric values, float64 [B] each.

    y_hat [B,K,F,2] predicted focal positions, pi [B,K] mode scores (logits unless ``scores="probs"``),
    y [B,F,2] ground truth, all in the same frame. Keys per k: minADE{k}, minADE{k}_emp, minFDE{k},
    MR{k}, brier-minFDE{k}.
    """
    out: dict[str, torch.Tensor] = {}
    for k in ks:
        y_k, pi_k = sort_modes(y_hat, pi, k)
        ade, fde = _errors(y_k, y)
        min_fde, best = fde.min(dim=1)  # first minimum on ties, like np.argmin
        p_best = _probabilities(pi_k, scores).gather(1, best[:, None])[:, 0]
        out[f"minADE{k}"] = ade.gather(1, best[:, None])[:, 0]
        out[f"minADE{k}_emp"] = ade.min(dim=1).values
        out[f"minFDE{k}"] = min_fde
        out[f"MR{k}"] = (fde > miss_threshold).all(dim=1).double()
        out[f"brier-minFDE{k}"] = min_fde + (1.0 - p_best) ** 2
    return out


def min_ade(y_hat: torch.Tensor, pi: torch.Tensor, y: torch.Tensor, k: int = 6) -> torch.Tensor:
    """ADE of the min-FDE mode among the top-k modes, per scenario [B] (AV2 leaderboard rule)."""
    return scenario_metrics(y_hat, pi, y, ks=(k,))[f"minADE{k}"]


def min_fde(y_hat: torch.Tensor, pi: torch.Tensor, y: torch.Tensor, k: int = 6) -> torch.Tensor:
    """Smallest endpoint error among the top-k modes, per scenario [B]."""
    return scenario_metrics(y_hat, pi, y, ks=(k,))[f"minFDE{k}"]


def miss(
    y_hat: torch.Tensor, pi: torch.Tensor, y: torch.Tensor, k: int = 6, threshold: float = MISS_THRESHOLD_M
) -> torch.Tensor:
    """1.0 where every top-k endpoint is farther than ``threshold`` (strict >), per scenario [B]."""
    return scenario_metrics(y_hat, pi, y, ks=(k,), miss_threshold=threshold)[f"MR{k}"]


def brier_min_fde(
    y_hat: torch.Tensor, pi: torch.Tensor, y: torch.Tensor, k: int = 6, scores: str = "logits"
) -> torch.Tensor:
    """minFDE_k + (1 - p of the min-FDE mode)^2, per scenario [B]."""
    return scenario_metrics(y_hat, pi, y, ks=(k,), scores=scores)[f"brier-minFDE{k}"]


def metric_names(ks: Sequence[int] = DEFAULT_KS) -> list[str]:
    """Names `scenario_metrics` returns, in a fixed order."""
    per_k = ("minADE{k}", "minADE{k}_emp", "minFDE{k}", "MR{k}", "brier-minFDE{k}")
    return [name.format(k=k) for k in ks for name in per_k]


def object_type_names() -> dict[int, str]:
    return {int(t): t.name.lower() for t in ObjectType}


class MetricAccumulator:
    """Exact scenario means of the metrics, overall and per type code (sum / count state, mergeable).

    >>> acc = MetricAccumulator()
    >>> acc.update(out["y_hat"], out["pi"], batch["y"][:, 0], types=batch["x_attr"][:, 0, 0])
    >>> acc.compute()["minFDE6"], acc.compute_by_type()["vehicle"]["MR6"]

    ``types`` are any non-negative integer codes (default names: ObjectType). Two accumulators (e.g. from
    two processes) combine with `merge`, or in place across ranks with `all_reduce`.
    """

    def __init__(
        self,
        ks: Sequence[int] = DEFAULT_KS,
        miss_threshold: float = MISS_THRESHOLD_M,
        scores: str = "logits",
        type_names: Mapping[int, str] | None = None,
    ) -> None:
        self.ks = tuple(ks)
        self.miss_threshold = miss_threshold
        self.scores = scores
        self.type_names = dict(type_names) if type_names is not None else object_type_names()
        self.names: list[str] = metric_names(self.ks)
        self.reset()

    def reset(self) -> None:
        # row t = sums of scenarios of type code t; counts likewise. Grown on demand.
        self.sums = torch.zeros(0, len(self.names), dtype=torch.float64)
        self.counts = torch.zeros(0, dtype=torch.int64)
        self.untyped_sum = torch.zeros(len(self.names), dtype=torch.float64)
        self.untyped_count = 0

    def _grow(self, n_types: int) -> None:
        if n_types > len(self.counts):
            pad = n_types - len(self.counts)
            self.sums = torch.cat([self.sums, torch.zeros(pad, len(self.names), dtype=torch.float64)])
            self.counts = torch.cat([self.counts, torch.zeros(pad, dtype=torch.int64)])

    @torch.no_grad()
    def update(
        self, y_hat: torch.Tensor, pi: torch.Tensor, y: torch.Tensor, types: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Add a batch; returns its per-scenario values (float64 [B] per metric)."""
        values = scenario_metrics(y_hat, pi, y, self.ks, self.miss_threshold, self.scores)
        table = torch.stack([values[n] for n in self.names], dim=1).cpu()  # [B, n_metrics]
        if types is None:
            self.untyped_sum += table.sum(0)
            self.untyped_count += table.shape[0]
        else:
            codes = torch.as_tensor(types).reshape(-1).long().cpu()
            if codes.shape[0] != table.shape[0]:
                raise ValueError(f"types has {codes.shape[0]} entries for {table.shape[0]} scenarios")
            if len(codes) and int(codes.min()) < 0:
                raise ValueError("type codes must be non-negative")
            self._grow(int(codes.max()) + 1 if len(codes) else 0)
            self.sums.index_add_(0, codes, table)
            self.counts += torch.bincount(codes, minlength=len(self.counts))
        return values

    @property
    def count(self) -> int:
        return int(self.counts.sum()) + self.untyped_count

    def merge(self, other: MetricAccumulator) -> MetricAccumulator:
        """Add another accumulator's state into this one (same metrics); returns self."""
        if other.names != self.names:
            raise ValueError("cannot merge accumulators of different metrics")
        self._grow(len(other.counts))
        n = len(other.counts)
        self.sums[:n] += other.sums
        self.counts[:n] += other.counts
        self.untyped_sum += other.untyped_sum
        self.untyped_count += other.untyped_count
        return self

    def all_reduce(self, max_types: int = 64) -> None:
        """Sum the state over torch.distributed ranks in place (no-op when not initialised)."""
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()):
            return
        self._grow(max_types)
        flat = torch.cat(
            [
                self.sums.reshape(-1),
                self.counts.double(),
                self.untyped_sum,
                torch.tensor([float(self.untyped_count)], dtype=torch.float64),
            ]
        )
        dist.all_reduce(flat)
        n_s = self.sums.numel()
        n_t = len(self.counts)
        self.sums = flat[:n_s].reshape(self.sums.shape).clone()
        self.counts = flat[n_s : n_s + n_t].round().long()
        self.untyped_sum = flat[n_s + n_t : n_s + n_t + len(self.names)].clone()
        self.untyped_count = int(flat[-1].round())

    def compute(self) -> dict[str, float]:
        """Mean of every metric over all scenarios seen (NaN when none)."""
        total = self.sums.sum(0) + self.untyped_sum
        n = self.count
        return {name: (float(total[i]) / n if n else float("nan")) for i, name in enumerate(self.names)}

    def compute_by_type(self) -> dict[str, dict[str, float]]:
        """Per type name: the metric means and the scenario count ("count"), for types seen."""
        out: dict[str, dict[str, float]] = {}
        for code in torch.nonzero(self.counts).reshape(-1).tolist():
            n = int(self.counts[code])
            row = {name: float(self.sums[code, i]) / n for i, name in enumerate(self.names)}
            row["count"] = n
            out[self.type_names.get(code, str(code))] = row
        return out


def mean_metrics(per_scenario: Iterable[Mapping[str, torch.Tensor]]) -> dict[str, float]:
    """Exact scenario means from a sequence of `scenario_metrics` outputs (one per batch)."""
    sums: dict[str, float] = {}
    count = 0
    for values in per_scenario:
        for name, v in values.items():
            sums[name] = sums.get(name, 0.0) + float(v.double().sum())
        count += len(next(iter(values.values())))
    return {name: s / count for name, s in sums.items()} if count else {}
