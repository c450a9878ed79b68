"""The ResNet-T GMM policy (LIBERO's ``bc_transformer_policy``), its stand-alone folders, and frozen
sentence encoders."""

from spread.models.gmm import GMMHead, sample_gmm
from spread.models.libero_compat import (
    libero_key_map,
    load_libero_state_dict,
    policy_config_from_libero,
    seeded_state_dict,
)
from spread.models.policy import (
    MODALITIES,
    PolicyBatchError,
    PolicyConfig,
    PolicyOutput,
    ResNetTPolicy,
)
from spread.models.pretrained import PolicyActor, PretrainedPolicy, PretrainedPolicyError
from spread.models.resnet import FiLMResNetEncoder
from spread.models.text import TextEncoder, TextEncoderUnavailable, get_text_encoder

__all__ = [
    "MODALITIES",
    "FiLMResNetEncoder",
    "GMMHead",
    "PolicyActor",
    "PolicyBatchError",
    "PolicyConfig",
    "PolicyOutput",
    "PretrainedPolicy",
    "PretrainedPolicyError",
    "ResNetTPolicy",
    "TextEncoder",
    "TextEncoderUnavailable",
    "get_text_encoder",
    "libero_key_map",
    "load_libero_state_dict",
    "policy_config_from_libero",
    "sample_gmm",
    "seeded_state_dict",
]
