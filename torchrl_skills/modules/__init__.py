"""Networks (plain nn.Modules) and their TensorDictModule wrappers."""
__all__ = []
# --- paper A: skills, encoders, heads ---
from torchrl_skills.modules.encoders import (  # noqa: E402
    MLPEncoder, ObservationEncoder, ResNet18SpatialSoftmax, SmallConvEncoder, SpatialSoftmax, make_camera_encoder,
)
from torchrl_skills.modules.heads import GMMGripperDistribution, GMMGripperHead  # noqa: E402
from torchrl_skills.modules.skills import (  # noqa: E402
    ContinuousSkillModule, ContinuousSkillPolicy, DiscreteSkillModule, DiscreteSkillPolicy, PrevActionWriter, SelectSkillModule,
    SkillActor, SkillModel, SkillModelConfig, Subpolicy, SubpolicyModule, VariationalModule, VariationalNetwork,
    make_skill_actor, make_skill_model,
)

__all__ += [
    "MLPEncoder", "ObservationEncoder", "ResNet18SpatialSoftmax", "SmallConvEncoder", "SpatialSoftmax",
    "make_camera_encoder", "GMMGripperDistribution", "GMMGripperHead",
    "ContinuousSkillModule", "ContinuousSkillPolicy", "DiscreteSkillModule", "DiscreteSkillPolicy",
    "PrevActionWriter", "SelectSkillModule", "SkillActor", "SkillModel", "SkillModelConfig", "Subpolicy", "SubpolicyModule",
    "VariationalModule", "VariationalNetwork", "make_skill_actor", "make_skill_model",
]
from torchrl_skills.modules.bc import (  # noqa: E402
    BC_DIST, BC_HIDDEN, BC_RECURRENT, BCModelConfig, bc_primers, make_bc_actor, make_bc_model,
)

__all__ += ["BCModelConfig", "make_bc_model", "make_bc_actor", "bc_primers", "BC_HIDDEN", "BC_DIST", "BC_RECURRENT"]
# --- paper B: visual encoders, decoders, policies ---
from torchrl_skills.modules.decoders import FitVidDecoder  # noqa: E402
from torchrl_skills.modules.fitvid import FITVID_PRESETS, FitVidBlock, FitVidEncoder, SqueezeExcite, to_float_image  # noqa: E402
from torchrl_skills.modules.policies import LOC_KEY, POLICY_PRESETS, SCALE_KEY, GaussianMLP, make_gaussian_policy  # noqa: E402
from torchrl_skills.modules.visual import (  # noqa: E402
    ENCODER_KINDS, R3MEncoder, ResNet18Encoder, load_r3m_state_dict, make_encoder_module, make_visual_encoder,
    precompute_latents,
)

__all__ += [
    "FITVID_PRESETS", "FitVidBlock", "FitVidEncoder", "FitVidDecoder", "SqueezeExcite", "to_float_image",
    "ResNet18Encoder", "R3MEncoder", "load_r3m_state_dict", "make_encoder_module",
    "ENCODER_KINDS", "make_visual_encoder", "precompute_latents",
    "POLICY_PRESETS", "LOC_KEY", "SCALE_KEY", "GaussianMLP", "make_gaussian_policy",
]
# --- paper A: PRISE baseline ---
from torchrl_skills.modules.prise import (  # noqa: E402
    PRISE_CODE, PRISE_CODE_BUFFER, PRISE_DIST, PRISE_HISTORY, PRISE_HISTORY_MASK, PRISE_LATENT, PRISE_REFILL,
    PRISE_TOKEN, PRISE_TOKEN_LOGITS, ActionEncoder, CausalHistoryEncoder, CodeBufferModule, CodeDecoder,
    CodeDecoderModule, CodeTokenizer, HistoryModule, PriseActor, PriseModel, PriseModelConfig, TokenPolicyModule,
    VectorQuantizer, demo_code_sequences, longest_prefix_tokens, make_prise_actor, make_prise_model,
)

__all__ += [
    "PRISE_LATENT", "PRISE_CODE", "PRISE_TOKEN_LOGITS", "PRISE_TOKEN", "PRISE_REFILL", "PRISE_DIST", "PRISE_HISTORY",
    "PRISE_HISTORY_MASK", "PRISE_CODE_BUFFER", "VectorQuantizer", "CausalHistoryEncoder", "ActionEncoder",
    "CodeDecoder", "PriseModelConfig", "PriseModel", "make_prise_model", "HistoryModule", "TokenPolicyModule",
    "CodeBufferModule", "CodeDecoderModule", "PriseActor", "make_prise_actor", "CodeTokenizer",
    "longest_prefix_tokens", "demo_code_sequences",
]
