"""Gaussian MLP behaviour-cloning policy over ``[latent; proprio]`` (Paper B).

Paper B (§3, A.1): ``a_t = pi([q_phi(I_t), s_t])``, an MLP with 4 hidden layers of 2048 units that
outputs a k-dimensional mean and variance parameterising a Gaussian from which actions are
sampled (k = 4 in MetaWorld, 7 in RoboMimic).

* :class:`GaussianMLP` is the math: ``(*inputs) -> (loc, scale)``, inputs concatenated on the
  last dimension.
* :func:`make_gaussian_policy` builds a torchrl ``ProbabilisticActor`` from it, optionally with
  an image encoder in front (``IMAGE -> LATENT``), so the same actor serves the "frozen",
  "finetune" and "lpft" adaptation modes (the encoder is part of the actor's graph; whether it
  is trained is decided by :mod:`torchrl_skills.adaptation`), the "random" reference (a randomly
  initialised encoder) and the "state" reference (no encoder, ``obs_keys`` = ground-truth state).

Distribution: ``"normal"`` (default; torchrl ``IndependentNormal``, the paper's plain Gaussian, no
squashing, so expert actions at exactly +-1 such as robosuite's gripper keep a finite likelihood)
or ``"tanh_normal"`` (torchrl ``TanhNormal`` bounded to ``[low, high]``). The deterministic action
(``InteractionType.DETERMINISTIC``, used for evaluation rollouts and for the held-out action MSE)
is the Gaussian mean (the tanh of the mean for ``tanh_normal``). Outside a
``set_interaction_type(InteractionType.RANDOM)`` context (which torchrl collectors set) the actor
returns this deterministic action; inside it, a sample.

Reference:
    Paper B, §3 (policy input) and Appendix A.1 (MLP 4 x 2048, Gaussian head).
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal

from torchrl_skills import keys
from torchrl_skills.modules.visual import make_encoder_module

__all__ = ["LOC_KEY", "POLICY_PRESETS", "SCALE_KEY", "GaussianMLP", "make_gaussian_policy"]

#: Hidden layers of the policy MLP per scale preset (``paper`` = 4 x 2048, Paper B A.1).
POLICY_PRESETS: dict[str, tuple[int, ...]] = {
    "smoke": (32, 32),
    "cpu": (256, 256, 256, 256),
    "paper": (2048, 2048, 2048, 2048),
}

#: Default entries the policy writes for its Gaussian parameters (aliases of :data:`torchrl_skills.keys.POLICY_LOC`
#: / :data:`torchrl_skills.keys.POLICY_SCALE`).
LOC_KEY = keys.POLICY_LOC
SCALE_KEY = keys.POLICY_SCALE


class GaussianMLP(nn.Module):
    """MLP with a diagonal Gaussian head: ``(*inputs) -> (loc [*B, A], scale [*B, A])``.

    Args:
        in_features (int): size of the concatenated inputs (e.g. latent 256 + proprio 9).
        action_dim (int): action size ``A``.

    Keyword Args:
        num_cells (sequence of int): hidden layer sizes. Defaults to ``(2048,) * 4`` (Paper B, A.1).
        activation (type): hidden activation class. Defaults to ``nn.ReLU`` (not stated in the paper).
        scale_mapping (str): torchrl ``NormalParamExtractor`` mapping for the scale. Defaults to
            ``"biased_softplus_1.0"`` (scale 1 at a zero pre-activation).
        scale_lb (float): minimum scale. Defaults to 1e-4.

    Examples:
        >>> head = GaussianMLP(16 + 9, 7, num_cells=POLICY_PRESETS["smoke"])
        >>> loc, scale = head(torch.randn(4, 16), torch.randn(4, 9))
        >>> loc.shape, scale.shape, bool((scale > 0).all())
        (torch.Size([4, 7]), torch.Size([4, 7]), True)
    """

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (2048, 2048, 2048, 2048),
        activation: type[nn.Module] = nn.ReLU,
        scale_mapping: str = "biased_softplus_1.0",
        scale_lb: float = 1e-4,
    ) -> None:
        super().__init__()
        if in_features <= 0 or action_dim <= 0:
            raise ValueError(f"in_features and action_dim must be positive, got {in_features}, {action_dim}")
        self.in_features = in_features
        self.action_dim = action_dim
        self.mlp = MLP(
            in_features=in_features,
            out_features=2 * action_dim,
            num_cells=list(num_cells),
            activation_class=activation,
        )
        self.extractor = NormalParamExtractor(scale_mapping=scale_mapping, scale_lb=scale_lb)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([i.to(torch.get_default_dtype()) for i in inputs], -1) if len(inputs) > 1 else inputs[0]
        if x.shape[-1] != self.in_features:
            raise ValueError(
                f"GaussianMLP built with in_features={self.in_features} got inputs of total size "
                f"{x.shape[-1]} (shapes {[tuple(i.shape) for i in inputs]}); rebuild it with in_features={x.shape[-1]}"
            )
        return self.extractor(self.mlp(x))


def make_gaussian_policy(
    head: GaussianMLP,
    *,
    encoder: nn.Module | None = None,
    obs_keys: Sequence[NestedKey] = (keys.LATENT, keys.STATE),
    image_key: NestedKey = keys.IMAGE,
    latent_key: NestedKey = keys.LATENT,
    action_key: NestedKey = keys.ACTION,
    loc_key: NestedKey = LOC_KEY,
    scale_key: NestedKey = SCALE_KEY,
    distribution: str = "normal",
    low: float = -1.0,
    high: float = 1.0,
) -> ProbabilisticActor:
    """Builds a ``ProbabilisticActor``: ``[encoder: image_key -> latent_key] -> head(obs_keys) -> action_key``.

    Args:
        head (GaussianMLP): the policy network; its inputs are the ``obs_keys`` entries, concatenated.

    Keyword Args:
        encoder (nn.Module or None): image encoder run first (``image_key -> latent_key``);
            ``None`` for the state-input reference or when latents are precomputed.
        obs_keys (sequence of NestedKey): entries fed to the head, in order. Defaults to
            ``(keys.LATENT, keys.STATE)``. For the ground-truth-state reference use e.g.
            ``(keys.OBJECT_STATE, keys.STATE)``.
        image_key, latent_key, action_key, loc_key, scale_key (NestedKey): entry names.
        distribution (str): ``"normal"`` (IndependentNormal) or ``"tanh_normal"`` (TanhNormal on
            ``[low, high]``). Defaults to ``"normal"``.
        low, high (float): TanhNormal bounds. Default to -1 and 1.

    Returns:
        ProbabilisticActor: reads ``obs_keys`` (or ``image_key`` + the non-latent ``obs_keys``),
        writes ``loc_key``, ``scale_key`` and ``action_key``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_skills.modules.fitvid import FitVidEncoder, FITVID_PRESETS
        >>> enc = FitVidEncoder(**FITVID_PRESETS["smoke"])
        >>> head = GaussianMLP(16 + 9, 7, num_cells=POLICY_PRESETS["smoke"])
        >>> actor = make_gaussian_policy(head, encoder=enc)
        >>> td = TensorDict({keys.IMAGE: torch.zeros(4, 3, 64, 64, dtype=torch.uint8),
        ...                  keys.STATE: torch.zeros(4, 9)}, [4])
        >>> actor(td)[keys.ACTION].shape
        torch.Size([4, 7])
    """
    obs_keys = list(obs_keys)
    if not obs_keys:
        raise ValueError("obs_keys must name at least one entry")
    dists = {"normal": IndependentNormal, "tanh_normal": TanhNormal}
    if distribution not in dists:
        raise ValueError(f"distribution={distribution!r}; expected one of {sorted(dists)}")
    modules = []
    if encoder is not None:
        if latent_key not in obs_keys:
            raise ValueError(
                f"the encoder writes latent_key={latent_key!r}, which is not among obs_keys={obs_keys}; "
                f"add it to obs_keys or pass latent_key="
            )
        modules.append(make_encoder_module(encoder, in_key=image_key, out_key=latent_key))
    modules.append(TensorDictModule(head, in_keys=obs_keys, out_keys=[loc_key, scale_key]))
    dist_kwargs = {"low": low, "high": high} if distribution == "tanh_normal" else {}
    return ProbabilisticActor(
        module=TensorDictSequential(*modules),
        in_keys={"loc": loc_key, "scale": scale_key},
        out_keys=[action_key],
        distribution_class=dists[distribution],
        distribution_kwargs=dist_kwargs,
    )
