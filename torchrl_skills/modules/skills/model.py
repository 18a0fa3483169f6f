"""The :class:`SkillModel` container (encoder, q, π^K, π^Z, π^A) and :func:`make_skill_model`."""
from __future__ import annotations

from tensordict import TensorDictBase
from torch import nn

from torchrl_skills import keys
from torchrl_skills.modules.encoders import ObservationEncoder, make_camera_encoder
from torchrl_skills.modules.skills.config import SkillModelConfig
from torchrl_skills.modules.skills.modules import (
    POSTERIOR_INDEX, POSTERIOR_PARAM, ContinuousSkillModule, DiscreteSkillModule, SubpolicyModule, VariationalModule,
)
from torchrl_skills.modules.skills.networks import (
    ContinuousSkillPolicy, DiscreteSkillPolicy, Subpolicy, VariationalNetwork,
)

__all__ = ["SkillModel", "encoder_from_config", "make_skill_model"]


class SkillModel(nn.Module):
    """Container of the encoder, q, π^K, π^Z and π^A (each a TensorDict module).

    Attributes:
        encoder (ObservationEncoder), q (VariationalModule), pi_k (DiscreteSkillModule),
        pi_z (ContinuousSkillModule), pi_a (SubpolicyModule), config (SkillModelConfig).

    Examples:
        >>> from torchrl_skills.testing.nets import tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> sorted(name for name, _ in model.named_children())
        ['encoder', 'pi_a', 'pi_k', 'pi_z', 'q']
    """

    def __init__(self, encoder, q, pi_k, pi_z, pi_a, config: SkillModelConfig | None = None) -> None:
        super().__init__()
        self.encoder, self.q, self.pi_k, self.pi_z, self.pi_a = encoder, q, pi_k, pi_z, pi_a
        self.config = config

    @property
    def networks(self) -> dict:
        return {"encoder": self.encoder, "q": self.q, "pi_k": self.pi_k, "pi_z": self.pi_z, "pi_a": self.pi_a}

    def infer_skills(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Segments ``[B, T]`` demos with q (e.g. for the Figure-2 plot); no sampling.

        Runs the encoder and q, then writes ``POSTERIOR_INDEX`` = argmax_k q(k_t) (int64 [B, T]) and
        ``POSTERIOR_PARAM`` = the posterior mean z of that skill ([B, T, Z]). Wrap in ``torch.no_grad()`` for
        evaluation.

        Examples:
            >>> from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config
            >>> model = make_skill_model(tiny_skill_config())
            >>> td = model.infer_skills(tiny_skill_batch(2, 5, config=model.config))
            >>> td[POSTERIOR_INDEX].shape, td[POSTERIOR_PARAM].shape
            (torch.Size([2, 5]), torch.Size([2, 5, 2]))
        """
        self.encoder(tensordict)
        self.q(tensordict)
        qk = self.q.tensor_keys
        idx = tensordict.get(qk.logits).argmax(-1)
        loc = tensordict.get(qk.loc)
        tensordict.set(POSTERIOR_INDEX, idx)
        tensordict.set(POSTERIOR_PARAM, loc.gather(-2, idx[..., None, None].expand(*idx.shape, 1, loc.shape[-1])).squeeze(-2))
        return tensordict


def encoder_from_config(cfg, *, film_dim: int = 0) -> ObservationEncoder:
    """The :class:`~torchrl_skills.modules.encoders.ObservationEncoder` of a model config (skill or BC).

    Reads ``image_keys``, ``camera``, ``camera_dim``, ``norm``, ``state_dim``, ``object_state_dim``,
    ``task_embedding_dim``, ``num_tasks``, ``task_embed_dim`` and ``normalize_inputs`` (absent = False); one camera encoder per image key, FiLM-ed by a
    ``film_dim``-d task vector when ``film_dim`` > 0.

    Examples:
        >>> enc = encoder_from_config(SkillModelConfig(image_keys=(), state_dim=9, num_tasks=3, task_embed_dim=4))
        >>> enc.feature_dim
        13
    """
    cams = [make_camera_encoder(cfg.camera, out_dim=cfg.camera_dim, norm=cfg.norm, film_dim=film_dim) for _ in cfg.image_keys]
    return ObservationEncoder(
        cams, image_keys=list(cfg.image_keys), state_dim=cfg.state_dim, object_state_dim=cfg.object_state_dim,
        task_embedding_dim=cfg.task_embedding_dim, num_tasks=cfg.num_tasks, task_embed_dim=cfg.task_embed_dim,
        normalize=bool(getattr(cfg, "normalize_inputs", False)),
    )


def make_skill_model(cfg: SkillModelConfig | None = None) -> SkillModel:
    """Builds a :class:`SkillModel` from a config (default: paper sizes).

    Examples:
        >>> from torchrl_skills.testing.nets import tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> model.encoder.feature_dim == model.q.net.gru.input_size - model.config.action_dim
        True
    """
    cfg = cfg or SkillModelConfig()
    encoder = encoder_from_config(cfg, film_dim=cfg.task_dim if cfg.film else 0)
    F_dim = encoder.feature_dim
    q = VariationalModule(VariationalNetwork(
        F_dim + cfg.action_dim, cfg.num_skills, cfg.param_dim, hidden_size=cfg.q_hidden, num_layers=cfg.q_layers,
        head_hidden=cfg.q_head_hidden, n_param_sets=cfg.n_param_sets, min_scale=cfg.param_min_scale,
        scale=cfg.q_scale, fixed_scale=cfg.q_fixed_scale,
    ))
    late = cfg.task_dim if cfg.prior_task_after_rnn else 0
    prev = cfg.action_dim if cfg.prior_prev_action else 0
    pi_k = DiscreteSkillModule(DiscreteSkillPolicy(
        F_dim + prev, cfg.num_skills, hidden_size=cfg.prior_hidden, num_layers=cfg.prior_layers,
        head_hidden=cfg.prior_head_hidden, late_dim=late, memory=cfg.prior_memory,
    ), prev_action_dim=prev)
    pi_z = ContinuousSkillModule(ContinuousSkillPolicy(
        F_dim + prev, cfg.num_skills, cfg.param_dim, hidden_size=cfg.prior_hidden, num_layers=cfg.prior_layers,
        head_hidden=cfg.prior_head_hidden, min_scale=cfg.param_min_scale, late_dim=late, memory=cfg.prior_memory,
    ), prev_action_dim=prev)
    pi_a = SubpolicyModule(Subpolicy(
        cfg.subpolicy_state_dim, cfg.param_dim, variant=cfg.subpolicy, num_skills=cfg.num_skills,
        skill_embed_dim=cfg.skill_embed_dim, lstm_hidden=cfg.lstm_hidden, markov_dim=cfg.markov_dim,
        markov_w_hidden=cfg.markov_w_hidden, markov_head_input=cfg.markov_head_input,
        compression_hidden=cfg.compression_hidden, mlp_hidden=cfg.subpolicy_mlp, tanh_loc=cfg.action_tanh_loc,
        arm_dim=cfg.arm_dim, n_components=cfg.n_components, gripper=cfg.gripper, min_scale=cfg.action_min_scale,
        normalize_state=cfg.normalize_inputs, cue_dim=cfg.object_state_dim if cfg.subpolicy_object_cue else 0,
    )).set_keys(state=cfg.subpolicy_key)
    return SkillModel(encoder, q, pi_k, pi_z, pi_a, cfg)


