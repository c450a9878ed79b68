"""M2Distill: replay + raw-feature L2 distillation of image, text and extra latents + policy KL."""

from spread.algos.base import AlgoSettings, Method, register
from spread.algos.er import replay_part
from spread.algos.parts import FeatureDistillation, PolicyDistillation, Teacher
from spread.algos.settings import DistillationSettings, ReplaySettings


def distillation_parts(cfg: AlgoSettings, kind: str, top_fraction: float) -> list:
    """Teacher + feature + policy distillation; the teacher comes last so it snapshots the final policy."""
    teacher = Teacher(cfg.teacher_mode, cfg.distill_on)
    weights = {
        "distill/image": cfg.lambda_image,
        "distill/text": cfg.lambda_text,
        "distill/extra": cfg.lambda_extra,
    }
    return [
        FeatureDistillation(teacher, kind, cfg.rank, weights, cfg.feature_reduction),
        PolicyDistillation(
            teacher, cfg.lambda_policy, cfg.policy_samples, top_fraction, cfg.policy_reduction
        ),
        teacher,
    ]


# M2Distill's policy KL uses every teacher sample and its feature distance is L2: SPREAD's
# algo.top_fraction and algo.distill_kind (SpreadSettings) are not read here
@register("m2distill", settings=(ReplaySettings, DistillationSettings))
def build(cfg: AlgoSettings) -> Method:
    return Method("m2distill", [replay_part(cfg), *distillation_parts(cfg, "l2", top_fraction=1.0)])
