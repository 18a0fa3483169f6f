"""Action heads: a Gaussian mixture over the arm dimensions plus a 2-way gripper categorical.

The distribution class :class:`GMMGripperDistribution` can be used as the ``distribution_class`` of a
:class:`tensordict.nn.ProbabilisticTensorDictModule`; the network :class:`GMMGripperHead` produces its
parameters (``logits``, ``loc``, ``scale``, ``gripper_logits``).

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, Appendix C.1: the arm is
    modelled by LIBERO's GMM head and the binary gripper dimension by a categorical distribution.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import distributions as D, nn

__all__ = ["GMMGripperDistribution", "GMMGripperHead", "make_mlp"]


def make_mlp(in_dim: int, out_dim: int, hidden: Sequence[int] = (), activation: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    """A plain MLP ``in_dim → hidden... → out_dim`` (no activation on the output).

    Examples:
        >>> import torch
        >>> make_mlp(4, 3, (8,))(torch.zeros(2, 4)).shape
        torch.Size([2, 3])
    """
    layers: list[nn.Module] = []
    last = in_dim
    for h in hidden:
        layers += [nn.Linear(last, int(h)), activation()]
        last = int(h)
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


class GMMGripperDistribution(D.Distribution):
    """Mixture of diagonal Gaussians over the arm dims, times a 2-way categorical over the gripper.

    The event is the full action ``[arm (A); gripper (1)]`` where the gripper is in ``{-1, +1}``
    (``> 0`` counts as closed, class 1). Without ``gripper_logits`` the event is the arm only.

    ``torch.distributions.MixtureSameFamily`` has neither ``mode`` nor ``rsample``; this class provides
    ``deterministic_sample`` (= ``mode``): the mean of the most likely component for the arm and the argmax
    class for the gripper, which is what :class:`~tensordict.nn.ProbabilisticTensorDictModule` uses under
    ``InteractionType.DETERMINISTIC``.

    Args:
        logits (Tensor): mixture logits, ``[..., M]``.
        loc (Tensor): component means, ``[..., M, A]``.
        scale (Tensor): component standard deviations (positive), ``[..., M, A]``.
        gripper_logits (Tensor, optional): ``[..., 2]`` logits for (open, closed).

    Examples:
        >>> import torch
        >>> d = GMMGripperDistribution(torch.zeros(4, 5), torch.zeros(4, 5, 6), torch.ones(4, 5, 6), torch.zeros(4, 2))
        >>> d.sample().shape, d.log_prob(torch.zeros(4, 7)).shape, d.deterministic_sample.shape
        (torch.Size([4, 7]), torch.Size([4]), torch.Size([4, 7]))
    """

    arg_constraints: dict = {}
    has_rsample = False

    def __init__(
        self,
        logits: torch.Tensor,
        loc: torch.Tensor,
        scale: torch.Tensor,
        gripper_logits: torch.Tensor | None = None,
        validate_args: bool | None = False,
    ) -> None:
        if loc.shape != scale.shape or loc.shape[:-1] != logits.shape:
            raise ValueError(
                f"GMMGripperDistribution: expected logits [..., M], loc and scale [..., M, A]; got logits "
                f"{tuple(logits.shape)}, loc {tuple(loc.shape)}, scale {tuple(scale.shape)}."
            )
        if gripper_logits is not None and gripper_logits.shape != logits.shape[:-1] + (2,):
            raise ValueError(
                f"GMMGripperDistribution: gripper_logits must have shape {tuple(logits.shape[:-1]) + (2,)}, "
                f"got {tuple(gripper_logits.shape)}."
            )
        self.mixture_logits = logits
        self.loc = loc
        self.scale = scale
        self.gripper_logits = gripper_logits
        self.arm_dim = loc.shape[-1]
        self.arm = D.MixtureSameFamily(
            D.Categorical(logits=logits), D.Independent(D.Normal(loc, scale), 1), validate_args=False
        )
        self.gripper = None if gripper_logits is None else D.Categorical(logits=gripper_logits, validate_args=False)
        event = self.arm_dim + (0 if gripper_logits is None else 1)
        super().__init__(logits.shape[:-1], torch.Size([event]), validate_args=False)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Log-density of ``value`` = ``[arm; gripper]`` (gripper sign gives the class)."""
        lp = self.arm.log_prob(value[..., : self.arm_dim])
        if self.gripper is not None:
            idx = (value[..., self.arm_dim] > 0).long()
            lp = lp + self.gripper.log_prob(idx)
        return lp

    def _gripper_value(self, idx: torch.Tensor) -> torch.Tensor:
        return (idx * 2 - 1).to(self.loc.dtype).unsqueeze(-1)

    def sample(self, sample_shape: torch.Size | Sequence[int] = torch.Size()) -> torch.Tensor:
        """Samples ``[*sample_shape, *batch, A(+1)]`` (no gradient)."""
        with torch.no_grad():
            arm = self.arm.sample(torch.Size(sample_shape))
            if self.gripper is None:
                return arm
            return torch.cat([arm, self._gripper_value(self.gripper.sample(torch.Size(sample_shape)))], -1)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """Mean of the most likely component for the arm; argmax class (as ±1) for the gripper."""
        best = self.mixture_logits.argmax(-1)
        idx = best[..., None, None].expand(*best.shape, 1, self.arm_dim)
        arm = self.loc.gather(-2, idx).squeeze(-2)
        if self.gripper is None:
            return arm
        return torch.cat([arm, self._gripper_value(self.gripper_logits.argmax(-1))], -1)

    @property
    def mode(self) -> torch.Tensor:
        return self.deterministic_sample

    @property
    def mean(self) -> torch.Tensor:
        arm = self.arm.mean
        if self.gripper is None:
            return arm
        p = self.gripper.probs
        return torch.cat([arm, (p[..., 1:] - p[..., :1])], -1)


class GMMGripperHead(nn.Module):
    """MLP producing the parameters of :class:`GMMGripperDistribution`.

    Args:
        in_dim (int): input size.

    Keyword Args:
        arm_dim (int): continuous action dims (6 for robosuite OSC).
        n_components (int): mixture components (DEPS 1, LIBERO 5).
        hidden (sequence of int): hidden layer sizes (paper: two layers of 1024).
        gripper (bool): add the 2-way gripper categorical (action dim = arm_dim + 1).
        min_scale (float): floor added to the softplus scale (LIBERO uses 1e-4).
        tanh_loc (bool): squash the component means to [-1, 1].

    Returns:
        ``(logits [..., M], loc [..., M, A], scale [..., M, A], gripper_logits [..., 2] or None)``.

    Examples:
        >>> import torch
        >>> head = GMMGripperHead(8, arm_dim=6, n_components=3, hidden=(16,))
        >>> [t.shape for t in head(torch.zeros(2, 8))]
        [torch.Size([2, 3]), torch.Size([2, 3, 6]), torch.Size([2, 3, 6]), torch.Size([2, 2])]
    """

    def __init__(
        self,
        in_dim: int,
        *,
        arm_dim: int = 6,
        n_components: int = 5,
        hidden: Sequence[int] = (1024, 1024),
        gripper: bool = True,
        min_scale: float = 1e-4,
        tanh_loc: bool = False,
    ) -> None:
        super().__init__()
        if n_components < 1 or arm_dim < 1:
            raise ValueError(f"GMMGripperHead: n_components and arm_dim must be >= 1, got {n_components}, {arm_dim}.")
        self.arm_dim, self.n_components, self.gripper = arm_dim, n_components, gripper
        self.min_scale, self.tanh_loc = min_scale, tanh_loc
        out = n_components * (1 + 2 * arm_dim) + (2 if gripper else 0)
        self.net = make_mlp(in_dim, out, hidden)
        # start with scales near 1: softplus(x) = 1  <=>  x = log(e - 1)
        with torch.no_grad():
            self.net[-1].bias.zero_()
        self._scale_shift = math.log(math.e - 1)

    @property
    def action_dim(self) -> int:
        return self.arm_dim + (1 if self.gripper else 0)

    def forward(self, x: torch.Tensor):
        M, A = self.n_components, self.arm_dim
        out = self.net(x)
        logits = out[..., :M]
        loc = out[..., M : M + M * A].unflatten(-1, (M, A))
        scale_raw = out[..., M + M * A : M + 2 * M * A].unflatten(-1, (M, A))
        loc = torch.tanh(loc) if self.tanh_loc else loc
        scale = F.softplus(scale_raw + self._scale_shift) + self.min_scale
        grip = out[..., M + 2 * M * A :] if self.gripper else None
        return logits, loc, scale, grip
