"""Distillation losses: SPREAD subspace (Eq. 2), M2Distill raw-feature L2, confidence-guided KL (Eq. 5).

All functions are plain torch, work in float32 and float64 on any device, and validate their inputs
(a ``ValueError`` that names the offending sizes or values). The teacher side is always detached:
gradients flow only into the student.

Conventions (see ``docs/losses_and_metrics.md`` for the derivations):

* A *feature matrix* is ``(D, M)``: D feature dimensions, M samples. Latents from the policy are
  ``(N, L, D)`` and become ``(D, N*L)`` through :func:`latents_to_matrix`, as the paper reshapes.
* Losses are *sums* by default (plain squared Frobenius norms, exactly as Eq. 2 prints), so their scale
  grows linearly with ``M = N*L``; pass ``reduction="mean"`` to divide by ``D*M``.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator, Mapping

import torch
from torch import Tensor
from torch.distributions import Distribution

__all__ = [
    "trusted_inputs",
    "latents_to_matrix",
    "subspace_projector",
    "subspace_distillation",
    "batched_subspace_distillation",
    "modality_subspace_loss",
    "modality_subspace_losses",
    "feature_l2_distillation",
    "policy_distillation",
    "num_confident_samples",
]

_REDUCTIONS = ("sum", "mean")


# ----------------------------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------------------------


_TRUSTED = contextvars.ContextVar("spread_losses_trusted", default=False)


@contextlib.contextmanager
def trusted_inputs() -> Iterator[None]:
    """Within: the losses skip their NaN / inf checks of the inputs (a host-device sync each on a
    GPU). For a caller that checks the losses it gets itself, as the trainer's training step does."""
    token = _TRUSTED.set(True)
    try:
        yield
    finally:
        _TRUSTED.reset(token)


def _check_finite(x: Tensor, name: str) -> None:
    if _TRUSTED.get():
        return
    if not torch.isfinite(x).all():
        n_bad = int((~torch.isfinite(x)).sum())
        raise ValueError(
            f"{name} has {n_bad} non-finite value(s) (NaN or inf) in a tensor of shape {tuple(x.shape)}"
        )


def _check_reduction(reduction: str) -> None:
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")


def _check_pair(teacher: Tensor, student: Tensor, min_dims: int, what: str) -> None:
    if not isinstance(teacher, Tensor) or not isinstance(student, Tensor):
        raise ValueError(
            "teacher and student must be torch tensors, got "
            f"{type(teacher).__name__} and {type(student).__name__}"
        )
    if teacher.dim() != min_dims or student.dim() != min_dims:
        raise ValueError(
            f"{what}: expected {min_dims}-D tensors, got teacher shape {tuple(teacher.shape)} and "
            f"student shape {tuple(student.shape)}"
        )
    if teacher.shape != student.shape:
        raise ValueError(
            f"{what}: teacher shape {tuple(teacher.shape)} does not match "
            f"student shape {tuple(student.shape)}"
        )
    if not (teacher.is_floating_point() and student.is_floating_point()):
        raise ValueError(f"{what}: expected floating-point tensors, got {teacher.dtype} and {student.dtype}")
    _check_finite(teacher, "teacher")
    _check_finite(student, "student")


def _check_rank(rank: int, d: int, m: int) -> None:
    if isinstance(rank, bool) or not isinstance(rank, int):
        raise ValueError(f"rank must be an int, got {rank!r}")
    limit = min(d, m)
    if not 1 <= rank <= limit:
        raise ValueError(
            f"rank must satisfy 1 <= rank <= min(D, M) = min({d}, {m}) = {limit}, got rank={rank}"
        )


# ----------------------------------------------------------------------------------------------------------
# Reshaping
# ----------------------------------------------------------------------------------------------------------


def latents_to_matrix(x: Tensor) -> Tensor:
    """Reshape latents ``(N, L, D)`` into the paper's feature matrix ``(D, N*L)``.

    Column ``n*L + l`` is the D-dimensional latent of batch item ``n`` at time step ``l``.
    """
    if not isinstance(x, Tensor):
        raise ValueError(f"latents must be a torch tensor, got {type(x).__name__}")
    if x.dim() != 3:
        raise ValueError(f"latents must have shape (N, L, D), got shape {tuple(x.shape)}")
    n, length, d = x.shape
    return x.reshape(n * length, d).transpose(0, 1)


# ----------------------------------------------------------------------------------------------------------
# The top-r projector with a degeneracy-safe backward
# ----------------------------------------------------------------------------------------------------------


# Relative width of the gap broadening. The eigensolve always runs in float64, so this is a modelling
# choice, not a precision floor: it caps the projector's gradient at ~1/(2e-6 * lambda_max) near a tie,
# while changing well-separated terms (gap >= 1e-3 lambda_max) by at most (1e-6/1e-3)^2 = 1e-6 relative.
DEFAULT_GAP_EPS = 1e-6


class _GramTopProjector(torch.autograd.Function):
    """P = V_r V_r^T for the top-``rank`` eigenvectors of a batch of symmetric PSD Gram matrices G = f f^T.

    The eigenvectors of G are the left singular vectors of f (eigenvalues sigma^2), and eigh gives the
    full basis, including the null space when M < D. Callers pass G in float64 so that squaring the
    singular values costs no accuracy for float32 features.

    Backward: with G = V diag(lambda) V^T, kept set K (top r) and dropped set J,
        dP = sum_{i in K, j in J} (v_i^T dG v_j) / (lambda_i - lambda_j) (v_i v_j^T + v_j v_i^T).
    Only kept/dropped pairs appear, so degeneracy *within* K or within J costs nothing. The one
    singular factor, 1/gap, is replaced by the Lorentzian-broadened gap / (gap^2 + eps^2): equal to
    1/gap up to a relative error eps^2/gap^2 when the subspace is well defined, bounded by 1/(2 eps)
    always, and exactly 0 when lambda_r == lambda_{r+1} (then no rotation direction is preferred).
    """

    @staticmethod
    def forward(ctx, gram: Tensor, rank: int, gap_eps: float, null_tol: float) -> Tensor:  # type: ignore[override]
        eigvals, eigvecs = torch.linalg.eigh(gram)  # ascending eigenvalues
        eigvals = eigvals.clamp_min(0.0)  # G is PSD; negative values are rounding
        d = eigvals.shape[-1]
        kept = torch.zeros_like(eigvals, dtype=torch.bool)
        kept[..., d - rank :] = True
        if null_tol > 0.0:  # never keep numerically-null directions (an arbitrary basis of rounding noise)
            kept &= eigvals > null_tol * eigvals[..., -1:]
        kept_vecs = eigvecs * kept.unsqueeze(-2).to(eigvecs.dtype)
        ctx.gap_eps = gap_eps
        ctx.save_for_backward(eigvals, eigvecs, kept)
        return kept_vecs @ eigvecs.transpose(-1, -2)

    @staticmethod
    def backward(ctx, grad_projector: Tensor):  # type: ignore[override]
        eigvals, eigvecs, kept = ctx.saved_tensors
        a = eigvecs.transpose(-1, -2) @ grad_projector @ eigvecs  # dL/dP in the eigenbasis
        a = 0.5 * (a + a.transpose(-1, -2))
        # pair (i, j) contributes only for i kept and j dropped; the kept set is a top block of the
        # spectrum, so the gap lambda_i - lambda_j is >= 0 there.
        pair = (kept.unsqueeze(-1) & ~kept.unsqueeze(-2)).to(a.dtype)
        gap = (eigvals.unsqueeze(-1) - eigvals.unsqueeze(-2)).clamp_min(0.0)
        # eps relative to the spectrum's scale, floored at gap_eps (unit-scale features) so that a
        # near-zero matrix gets a bounded gradient rather than one that grows like 1/||f||^2.
        eps = ctx.gap_eps * eigvals[..., -1:].clamp_min(1.0).unsqueeze(-1)
        coeff = a * pair * (gap / (gap * gap + eps * eps))
        # dL/dG = V C V^T; returned symmetrised because G is symmetric.
        grad_gram = eigvecs @ (coeff + coeff.transpose(-1, -2)) @ eigvecs.transpose(-1, -2)
        return grad_gram, None, None, None


def _gram(features: Tensor) -> Tensor:
    work = features.to(torch.float64)
    return work @ work.transpose(-1, -2)


def _resolve_gap_eps(gap_eps: float | None) -> float:
    eps = DEFAULT_GAP_EPS if gap_eps is None else float(gap_eps)
    if not (eps > 0.0 and math.isfinite(eps)):
        raise ValueError(f"gap_eps must be a positive finite number, got {gap_eps}")
    return eps


def _resolve_null_tol(null_tol: float | None) -> float:
    if null_tol is None:
        return 0.0
    tol = float(null_tol)
    if not 0.0 <= tol < 1.0:
        raise ValueError(f"null_tol must be in [0, 1), got {null_tol}")
    return tol


def subspace_projector(
    features: Tensor, rank: int, gap_eps: float | None = None, null_tol: float | None = None
) -> Tensor:
    """Orthogonal projector ``U_r U_r^T`` onto the span of the top-``rank`` left singular vectors.

    ``features`` is ``(D, M)`` or a batch ``(B, D, M)``; the result is ``(D, D)`` / ``(B, D, D)`` in the
    input dtype. Differentiable with a degeneracy-safe backward (see :func:`subspace_distillation`).
    """
    if not isinstance(features, Tensor) or features.dim() not in (2, 3):
        shape = tuple(features.shape) if isinstance(features, Tensor) else type(features).__name__
        raise ValueError(f"features must be a (D, M) or (B, D, M) tensor, got {shape}")
    _check_finite(features, "features")
    _check_rank(rank, features.shape[-2], features.shape[-1])
    projector = _GramTopProjector.apply(
        _gram(features), rank, _resolve_gap_eps(gap_eps), _resolve_null_tol(null_tol)
    )
    return projector.to(features.dtype)


# ----------------------------------------------------------------------------------------------------------
# SPREAD (Eq. 2)
# ----------------------------------------------------------------------------------------------------------


def batched_subspace_distillation(
    teacher: Tensor,
    student: Tensor,
    rank: int,
    reduction: str = "sum",
    gap_eps: float | None = None,
    null_tol: float | None = None,
) -> Tensor:
    """Eq. 2 for a batch of ``(B, D, M)`` matrix pairs in one batched eigendecomposition; returns ``(B,)``.

    Used to compute all modalities of a policy at once (they share D and M). See
    :func:`subspace_distillation` for the definition and the degenerate-spectrum behaviour.
    """
    _check_pair(teacher, student, 3, "batched_subspace_distillation")
    _check_reduction(reduction)
    _, d, m = teacher.shape
    _check_rank(rank, d, m)
    eps = _resolve_gap_eps(gap_eps)
    tol = _resolve_null_tol(null_tol)
    # Gram form of Eq. 2: with G_t = f_t f_t^T, G_s = f_s f_s^T, C = f_t f_s^T (all D x D, float64),
    #   L = <P_t + P_s, G_t + G_s> - 2 <P_t P_s, C + C^T>.
    # Only three D x M products, and G_s is the matrix the eigensolve needs anyway. The terms cancel
    # as student -> teacher; in float64 the absolute error is ~1e-16 * trace(G), hence the clamp at 0.
    ft = teacher.detach().to(torch.float64)
    fs = student.to(torch.float64)
    gram_t = ft @ ft.transpose(-1, -2)
    gram_s = fs @ fs.transpose(-1, -2)
    cross = ft @ fs.transpose(-1, -2)
    with torch.no_grad():
        proj_t = _GramTopProjector.apply(gram_t, rank, eps, tol)
    proj_s = _GramTopProjector.apply(gram_s, rank, eps, tol)
    loss = ((proj_t + proj_s) * (gram_t + gram_s)).sum(dim=(-2, -1))
    loss = loss - 2.0 * ((proj_t @ proj_s) * (cross + cross.transpose(-1, -2))).sum(dim=(-2, -1))
    loss = loss.clamp_min(0.0).to(student.dtype)
    if reduction == "mean":
        loss = loss / (d * m)
    return loss


def subspace_distillation(
    teacher: Tensor,
    student: Tensor,
    rank: int,
    reduction: str = "sum",
    gap_eps: float | None = None,
    null_tol: float | None = None,
) -> Tensor:
    """SPREAD's subspace representation distillation loss, Eq. 2 of the paper, on ``(D, M)`` matrices.

        L = ||U_t U_t^T f_t - U_s U_s^T f_s||_F^2 + ||U_t U_t^T f_s - U_s U_s^T f_t||_F^2

    with U the top-``rank`` left singular vectors. The first term matches the features' content inside
    each model's principal subspace, the second penalises the mismatch of the subspaces themselves.
    ``teacher`` is detached; the gradient reaches ``student`` through ``f_s`` and ``P_s = U_s U_s^T``.

    Scale: ``reduction="sum"`` (default) is Eq. 2 exactly; it grows linearly with M = N*L, so loss
    weights tuned at one batch size do not transfer to another. ``"mean"`` divides by ``D*M``.
    ``rank == min(D, M)`` is allowed; with ``M >= D`` it gives ``P = I`` and ``L = 2 ||f_t - f_s||_F^2``.

    Degenerate spectra. The loss depends on the student's SVD only through P_s, whose derivative
    involves 1 / (sigma_i^2 - sigma_j^2) only for kept i and dropped j; repeated or vanishing singular
    values inside the kept set or inside the dropped set are harmless and the gradient there is exact.
    When ``sigma_r == sigma_{r+1}`` the top-r subspace is not unique:

    * forward: the projector of the r eigenvectors that ``torch.linalg.eigh`` orders last (an arbitrary
      but deterministic choice inside the tied eigenspace), so the loss value depends on that choice;
    * gradient: each kept/dropped gap g enters as g / (g^2 + eps^2) instead of 1/g, with
      ``eps = gap_eps * max(lambda_max, 1)``, lambda = sigma^2 and ``gap_eps`` = ``DEFAULT_GAP_EPS`` = 1e-6
      unless given. An exact tie contributes zero, a near-tie a bounded term (at most 1/(2 eps)), a
      well-separated gap the exact derivative (relative change eps^2/gap^2). Ties at sigma = 0 (a
      rank-deficient batch with rank above its true rank) are harmless anyway: their terms are
      multiplied by the features' components along the null space, which are zero.
      The loss and its gradients are always finite.

    Rank above the features' own rank. If ``rank(f) = q < rank`` (in ResNet-T: the language token is
    constant over time and within one task, rank 1 per task in the batch; the linear joint / gripper
    encoders give rank <= 8 / 3), "the top-r singular vectors" are the range of f plus ``rank - q``
    arbitrary null-space directions (numerically, eigenvectors of rounding noise). Eq. 2's cross term
    depends on that arbitrary choice. By default we keep Eq. 2 as printed (whatever eigh returns);
    ``null_tol`` (e.g. 1e-6) never keeps directions with ``lambda <= null_tol * lambda_max``, so the
    projector becomes the range projector: well defined, at the price of an effective rank below
    ``rank`` for such modalities.

    Raises ``ValueError`` for non-2-D or mismatched shapes, ``rank`` outside ``[1, min(D, M)]`` and
    non-finite inputs.
    """
    _check_pair(teacher, student, 2, "subspace_distillation")
    _check_rank(rank, *teacher.shape)
    return batched_subspace_distillation(
        teacher.unsqueeze(0),
        student.unsqueeze(0),
        rank,
        reduction=reduction,
        gap_eps=gap_eps,
        null_tol=null_tol,
    )[0]


def modality_subspace_loss(
    teacher_latents: Tensor,
    student_latents: Tensor,
    rank: int,
    reduction: str = "sum",
    null_tol: float | None = None,
) -> Tensor:
    """Eq. 2 on one modality's latents ``(N, L, D)``, reshaped to ``(D, N*L)`` as in the paper."""
    _check_pair(teacher_latents, student_latents, 3, "modality_subspace_loss")
    return subspace_distillation(
        latents_to_matrix(teacher_latents),
        latents_to_matrix(student_latents),
        rank,
        reduction=reduction,
        null_tol=null_tol,
    )


def modality_subspace_losses(
    teacher_latents: Mapping[str, Tensor],
    student_latents: Mapping[str, Tensor],
    rank: int,
    reduction: str = "sum",
    null_tol: float | None = None,
) -> dict[str, Tensor]:
    """Eq. 2 per modality for dicts ``modality -> (N, L, D)``; one batched eigh for all modalities.

    Returns ``{modality: scalar loss}`` in the student dict's order. Both dicts must have the same keys
    and, per key, the same shape; all modalities must share ``(N, L, D)`` to be batched together
    (the ResNet-T policy gives every token the same width).
    """
    names = list(student_latents)
    if set(names) != set(teacher_latents):
        raise ValueError(
            f"teacher and student latents have different modalities: teacher {sorted(teacher_latents)}, "
            f"student {sorted(student_latents)}"
        )
    if not names:
        raise ValueError("no modalities given")
    shapes = {name: tuple(student_latents[name].shape) for name in names}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"all modalities must share one (N, L, D) shape to be batched, got {shapes}")
    for name in names:
        _check_pair(teacher_latents[name], student_latents[name], 3, f"modality {name!r}")
    teacher = torch.stack([latents_to_matrix(teacher_latents[name]) for name in names])
    student = torch.stack([latents_to_matrix(student_latents[name]) for name in names])
    losses = batched_subspace_distillation(teacher, student, rank, reduction=reduction, null_tol=null_tol)
    return dict(zip(names, losses.unbind(0)))


# ----------------------------------------------------------------------------------------------------------
# M2Distill raw-feature L2
# ----------------------------------------------------------------------------------------------------------


def feature_l2_distillation(teacher: Tensor, student: Tensor, reduction: str = "sum") -> Tensor:
    """M2Distill's latent-space distillation: ``||f_t - f_s||_F^2`` on the raw features.

    Works on any matching shapes, e.g. the ``(D, M)`` matrices SPREAD uses or the ``(N, L, D)``
    latents. ``reduction="sum"`` (default) is the squared Frobenius norm M2Distill writes as the L2
    distance between the previous and the current step's latents; it is on the same scale as Eq. 2
    (for ``rank = D <= M`` the SPREAD loss is exactly twice this), which is what lets SPREAD reuse
    M2Distill's loss weights. ``"mean"`` is the mean squared error. Teacher detached.
    """
    if not isinstance(teacher, Tensor) or not isinstance(student, Tensor):
        raise ValueError("teacher and student must be torch tensors")
    _check_pair(teacher, student, teacher.dim(), "feature_l2_distillation")
    _check_reduction(reduction)
    diff = student - teacher.detach()
    loss = diff.square().sum()
    return loss / diff.numel() if reduction == "mean" else loss


# ----------------------------------------------------------------------------------------------------------
# Confidence-guided policy distillation (Eq. 5, as a KL)
# ----------------------------------------------------------------------------------------------------------


def num_confident_samples(num_samples: int, top_fraction: float) -> int:
    """M = floor(top_fraction * B), with a 1e-9 tolerance so that e.g. 0.29 * 100 gives 29, not 28."""
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
    if not (isinstance(top_fraction, int | float) and 0.0 < top_fraction <= 1.0):
        raise ValueError(f"top_fraction must be in (0, 1], got {top_fraction!r}")
    kept = math.floor(top_fraction * num_samples + 1e-9)
    if kept < 1:
        raise ValueError(
            f"top_fraction={top_fraction} keeps floor({top_fraction} * {num_samples}) = {kept} samples; "
            "need at least 1 (raise num_samples or top_fraction)"
        )
    return kept


def policy_distillation(
    teacher_dist: Distribution,
    student_dist: Distribution,
    num_samples: int,
    top_fraction: float = 0.9,
    reduction: str = "mean",
) -> Tensor:
    """Confidence-guided policy distillation: Monte Carlo KL(pi_teacher || pi_student) on confident samples.

    For every state (every element of the distributions' batch shape, e.g. ``(N, L)``), draw
    ``B = num_samples`` actions from the frozen teacher (no gradient through sampling), keep the
    ``M = floor(top_fraction * B)`` with the highest teacher log-probability, and return

        mean over states and kept samples of  log pi_teacher(a) - log pi_student(a).

    ``reduction="sum"`` sums the per-state means over the states instead of averaging them, the
    analogue of Eq. 2's sum over the batch (its scale grows with ``N * L``).

    ``top_fraction = 1.0`` is the plain Monte Carlo KL estimate. Below 1 the estimate is biased (it
    ignores the teacher's low-density tails, which is the paper's point); it is still exactly zero when
    student == teacher and its gradient pulls the student towards the teacher.

    Sign: the paper's Eq. 5 prints mean(log pi^k - log pi^{k-1}) (student minus teacher); minimising that
    would push the student *away* from the teacher's samples. We implement the KL, teacher minus student.

    Gradient flows only into ``student_dist``'s parameters. Both distributions must have the same batch
    and event shapes (event ``(7,)`` for LIBERO actions, but any event shape works).
    """
    for name, dist in (("teacher_dist", teacher_dist), ("student_dist", student_dist)):
        if not isinstance(dist, Distribution):
            raise ValueError(f"{name} must be a torch.distributions.Distribution, got {type(dist).__name__}")
    if teacher_dist.batch_shape != student_dist.batch_shape:
        raise ValueError(
            f"batch shapes differ: teacher {tuple(teacher_dist.batch_shape)}, "
            f"student {tuple(student_dist.batch_shape)}"
        )
    if teacher_dist.event_shape != student_dist.event_shape:
        raise ValueError(
            f"event shapes differ: teacher {tuple(teacher_dist.event_shape)}, "
            f"student {tuple(student_dist.event_shape)}"
        )
    _check_reduction(reduction)
    kept = num_confident_samples(num_samples, top_fraction)
    with torch.no_grad():
        actions = teacher_dist.sample((num_samples,))  # (B, *batch, *event)
        teacher_logp = teacher_dist.log_prob(actions)  # (B, *batch)
        if kept < num_samples:
            teacher_logp, top_idx = teacher_logp.topk(kept, dim=0)
            event_dims = len(teacher_dist.event_shape)
            index = top_idx.reshape(*top_idx.shape, *([1] * event_dims)).expand(
                *top_idx.shape, *teacher_dist.event_shape
            )
            actions = actions.gather(0, index)
    _check_finite(teacher_logp, "teacher log-probabilities")
    student_logp = student_dist.log_prob(actions)
    per_state = (teacher_logp - student_logp).mean(0)
    return per_state.sum() if reduction == "sum" else per_state.mean()
