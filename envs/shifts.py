"""Distribution-shift knobs: camera pose, object colours, action noise (robot choice is the env's argument).

The knobs are simulator-agnostic: :func:`orbit_camera`, :class:`CameraOrbit` and :class:`ColorRandomizer`
take a raw ``mujoco.MjModel`` / ``mujoco.MjData`` (robosuite's ``sim.model`` / ``sim.data`` wrappers work
too), so the robosuite and MetaWorld envs share them. Every random draw comes from the ``numpy.random.Generator``
the caller passes, so a seeded env reproduces its shifts; the envs re-apply the knobs after every reset.

Each knob remembers the model's original values the first time it touches a model and always samples
*from the originals*, so re-applying never accumulates edits. A robosuite hard reset builds a new model
(the edits are lost there anyway); the knob notices the new model and re-reads its originals.

Reference:
    Zhao, Karamcheti, Kollar, Finn, Liang, "What Makes Representation Learning from Videos Hard for
    Control?" (camera, visual-feature and suboptimal-behaviour shifts).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.transforms import Transform

__all__ = ["orbit_camera", "camera_target", "CameraOrbit", "ColorRandomizer", "ActionNoise", "NoisyPolicy"]


def _raw_model(model):
    """The raw ``mujoco.MjModel`` behind robosuite's wrapper (or ``model`` itself)."""
    import mujoco

    return model if isinstance(model, mujoco.MjModel) else model._model


def _raw_data(data):
    """The raw ``mujoco.MjData`` behind robosuite's wrapper (or ``data`` itself)."""
    import mujoco

    return data if isinstance(data, mujoco.MjData) else data._data


def _camera_id(model, camera: str | int) -> int:
    import mujoco

    if isinstance(camera, (int, np.integer)):
        if not 0 <= int(camera) < model.ncam:
            raise ValueError(f"camera id {camera} out of range: the model has {model.ncam} cameras")
        return int(camera)
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        raise ValueError(f"unknown camera {camera!r}; valid cameras: {names}")
    return cid


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` radians about unit ``axis`` (Rodrigues)."""
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def camera_target(model, data, camera: str | int) -> np.ndarray:
    """The point a camera looks at: the first surface its optical axis hits (the table, for table cameras).

    Falls back to the point ``model.stat.extent`` ahead of the camera when the axis hits nothing.

    Returns:
        a float64 array of shape (3,), world coordinates.
    """
    import mujoco

    model, data = _raw_model(model), _raw_data(data)
    cid = _camera_id(model, camera)
    pos = data.cam_xpos[cid].copy()
    forward = -data.cam_xmat[cid].reshape(3, 3)[:, 2]
    geomid = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(model, data, pos, forward, None, 1, -1, geomid)
    if dist < 0:
        dist = float(model.stat.extent)
    return pos + dist * forward


def orbit_camera(model, data, camera: str | int, yaw_deg: float, pitch_deg: float, target=None) -> None:
    """Rotate a camera about a target point by yaw (about world z) and pitch (about the camera's right axis).

    Positive yaw turns the camera counter-clockwise seen from above; positive pitch moves it up (it then
    looks down more steeply). The camera keeps looking at the target, and its horizon stays level. The
    edit goes to ``model.cam_pos`` / ``model.cam_quat`` (relative to the camera's parent body) and is
    followed by ``mujoco.mj_forward``, since ``mj_kinematics`` alone does not move cameras.

    Args:
        model: ``mujoco.MjModel`` (or robosuite's wrapper).
        data: ``mujoco.MjData`` matching ``model``.
        camera: camera name or id.
        yaw_deg: yaw in degrees.
        pitch_deg: pitch in degrees.
        target: xyz to orbit about; default :func:`camera_target` (the surface the camera looks at).

    Raises:
        ValueError: an unknown camera (the valid names are listed).

    Examples:
        >>> import mujoco
        >>> xml = '''<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
        ...   <camera name="cam" pos="0 -1 1" xyaxes="1 0 0 0 1 1"/></worldbody></mujoco>'''
        >>> m = mujoco.MjModel.from_xml_string(xml); d = mujoco.MjData(m); mujoco.mj_forward(m, d)
        >>> orbit_camera(m, d, "cam", yaw_deg=90.0, pitch_deg=0.0)
        >>> [round(float(v), 3) + 0.0 for v in d.cam_xpos[0]]  # moved a quarter turn around the looked-at point
        [1.0, 0.0, 1.0]
    """
    import mujoco

    model, data = _raw_model(model), _raw_data(data)
    cid = _camera_id(model, camera)
    mujoco.mj_forward(model, data)
    target = camera_target(model, data, cid) if target is None else np.asarray(target, dtype=np.float64)
    pos = data.cam_xpos[cid].copy()
    mat = data.cam_xmat[cid].reshape(3, 3).copy()
    r_yaw = _rot(np.array([0.0, 0.0, 1.0]), math.radians(yaw_deg))
    right = r_yaw @ mat[:, 0]
    # rotating about +right moves the camera down; positive pitch means up
    rot = _rot(right, -math.radians(pitch_deg)) @ r_yaw
    new_pos = target + rot @ (pos - target)
    new_mat = rot @ mat
    body = model.cam_bodyid[cid]
    body_pos = data.xpos[body]
    body_mat = data.xmat[body].reshape(3, 3)
    model.cam_pos[cid] = body_mat.T @ (new_pos - body_pos)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (body_mat.T @ new_mat).reshape(-1))
    model.cam_quat[cid] = quat
    mujoco.mj_forward(model, data)


def _sample(value: float | Sequence[float], rng: np.random.Generator) -> float:
    if isinstance(value, (int, float)):
        return float(value)
    low, high = value
    return float(rng.uniform(low, high))


def _check_range(name: str, value) -> None:
    if isinstance(value, (int, float)):
        return
    if not (isinstance(value, (tuple, list)) and len(value) == 2 and value[0] <= value[1]):
        raise ValueError(f"CameraOrbit.{name} must be a number or a (low, high) pair with low <= high, got {value!r}")


@dataclass
class CameraOrbit:
    """Orbit a camera about the point it looks at, by a fixed or a per-episode random yaw/pitch.

    A number is a fixed angle; a ``(low, high)`` pair is sampled uniformly each time :meth:`apply` runs
    (the envs call it after every reset, with their seeded generator). Angles are in degrees and always
    relative to the model's *original* camera pose, so applying twice does not add up.

    Args:
        camera: camera name or id (default ``"agentview"``).
        yaw: degrees, or a (low, high) range.
        pitch: degrees, or a (low, high) range.
        target: xyz to orbit about; default: the surface the original camera looks at.

    Examples:
        >>> import mujoco, numpy as np
        >>> xml = '''<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
        ...   <camera name="cam" pos="0 -1 1" xyaxes="1 0 0 0 1 1"/></worldbody></mujoco>'''
        >>> m = mujoco.MjModel.from_xml_string(xml); d = mujoco.MjData(m)
        >>> knob = CameraOrbit("cam", yaw=(-10.0, 10.0), pitch=5.0)
        >>> yaw, pitch = knob.apply(m, d, np.random.default_rng(0))
        >>> -10 <= yaw <= 10, pitch
        (True, 5.0)
    """

    camera: str | int = "agentview"
    yaw: float | tuple[float, float] = 0.0
    pitch: float | tuple[float, float] = 0.0
    target: tuple[float, float, float] | None = None
    _model: Any = field(default=None, init=False, repr=False, compare=False)
    _base: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        _check_range("yaw", self.yaw)
        _check_range("pitch", self.pitch)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_model"] = state["_base"] = None
        return state

    def sample(self, rng: np.random.Generator | None = None) -> tuple[float, float]:
        """Draw (yaw, pitch) in degrees."""
        rng = np.random.default_rng() if rng is None else rng
        return _sample(self.yaw, rng), _sample(self.pitch, rng)

    def restore(self, model, data) -> None:
        """Put the camera back where it was before this knob first touched ``model``."""
        import mujoco

        model, data = _raw_model(model), _raw_data(data)
        if self._model is model:
            cid = _camera_id(model, self.camera)
            model.cam_pos[cid], model.cam_quat[cid] = self._base[0], self._base[1]
            mujoco.mj_forward(model, data)

    def apply(self, model, data, rng: np.random.Generator | None = None) -> tuple[float, float]:
        """Restore the original pose, then orbit by freshly drawn angles. Returns (yaw, pitch)."""
        import mujoco

        model, data = _raw_model(model), _raw_data(data)
        cid = _camera_id(model, self.camera)
        if self._model is not model:
            mujoco.mj_forward(model, data)
            target = camera_target(model, data, cid) if self.target is None else np.asarray(self.target, float)
            self._model = model
            self._base = (model.cam_pos[cid].copy(), model.cam_quat[cid].copy(), target)
        pos, quat, target = self._base
        model.cam_pos[cid] = pos
        model.cam_quat[cid] = quat
        yaw, pitch = self.sample(rng)
        orbit_camera(model, data, cid, yaw, pitch, target=target)
        return yaw, pitch


@dataclass
class ColorRandomizer:
    """Random colours for named bodies / geoms, or for the whole scene, drawn per episode.

    MuJoCo colours a geom with its material's ``mat_rgba`` when it has one (``geom_matid >= 0``),
    otherwise with ``geom_rgba``; a material's texture is *multiplied* by that rgba. Textures and
    ``mat_texid`` are copied into the render context when it is created, so editing them afterwards has
    no effect; what works live is the rgba and each geom's ``geom_matid``. Two modes:

    - ``"flat"`` (default): each target geom gets ``geom_matid = -1`` (texture and material dropped) and a
      random ``geom_rgba``: a uniform colour, and nothing outside the targets changes.
    - ``"tint"``: geoms with a material get a random ``mat_rgba`` (texture kept, tinted; every geom sharing
      that material changes too), the others a random ``geom_rgba``.

    Alpha is kept. Colours are uniform in [0, 1]^3 per target *body* (all geoms of one body share one
    colour) or per geom when ``geoms`` are named. robosuite's ``DomainRandomizationWrapper`` colour path is
    broken on MuJoCo 3.3 and is not used.

    Args:
        bodies: body names; each body's subtree is recoloured. ``None`` with ``geoms=None``: every geom.
        geoms: geom names, recoloured individually.
        mode: ``"flat"`` or ``"tint"``.

    Examples:
        >>> import mujoco, numpy as np
        >>> xml = '''<mujoco><worldbody><body name="box"><geom name="g" type="box" size=".1 .1 .1"
        ...   rgba="1 0 0 1"/></body><geom name="floor" type="plane" size="1 1 .1"/></worldbody></mujoco>'''
        >>> m = mujoco.MjModel.from_xml_string(xml)
        >>> colors = ColorRandomizer(bodies=["box"]).apply(m, np.random.default_rng(0))
        >>> sorted(colors), m.geom_rgba.shape
        (['box'], (2, 4))
    """

    bodies: Sequence[str] | None = None
    geoms: Sequence[str] | None = None
    mode: str = "flat"
    _model: Any = field(default=None, init=False, repr=False, compare=False)
    _base: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.mode not in ("flat", "tint"):
            raise ValueError(f"ColorRandomizer.mode must be 'flat' or 'tint', got {self.mode!r}")
        if isinstance(self.bodies, str) or isinstance(self.geoms, str):
            raise TypeError("ColorRandomizer.bodies / geoms take a list of names, e.g. bodies=['cube_main']")

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_model"] = state["_base"] = None
        return state

    def groups(self, model) -> dict[str, np.ndarray]:
        """Target name -> the geom ids that share one colour.

        Raises:
            ValueError: an unknown body or geom name (the valid names are listed).
        """
        import mujoco

        model = _raw_model(model)
        out: dict[str, np.ndarray] = {}
        if self.bodies is None and self.geoms is None:
            for g in range(model.ngeom):
                out[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"] = np.array([g])
            return out
        if self.bodies:
            # subtree membership: walk each body's parents up to the world
            parents = model.body_parentid
            for name in self.bodies:
                bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
                if bid < 0:
                    valid = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(model.nbody)]
                    raise ValueError(f"ColorRandomizer: unknown body {name!r}; valid bodies: {valid}")
                in_tree = np.zeros(model.nbody, dtype=bool)
                for b in range(model.nbody):
                    c = b
                    while c != 0 and c != bid:
                        c = parents[c]
                    in_tree[b] = c == bid
                out[name] = np.flatnonzero(in_tree[model.geom_bodyid])
        for name in self.geoms or ():
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
            if gid < 0:
                valid = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(model.ngeom)]
                raise ValueError(f"ColorRandomizer: unknown geom {name!r}; valid geoms: {valid}")
            out[name] = np.array([gid])
        return out

    def restore(self, model) -> None:
        """Put back the colours (and materials) ``model`` had before this knob first touched it."""
        model = _raw_model(model)
        if self._model is model:
            geom_rgba, geom_matid, mat_rgba, _ = self._base
            model.geom_rgba[:], model.geom_matid[:], model.mat_rgba[:] = geom_rgba, geom_matid, mat_rgba

    def apply(self, model, rng: np.random.Generator | None = None) -> dict[str, tuple[float, float, float]]:
        """Restore the original colours, then draw new ones. Returns target name -> rgb."""
        model = _raw_model(model)
        rng = np.random.default_rng() if rng is None else rng
        if self._model is not model:
            self._model = model
            self._base = (model.geom_rgba.copy(), model.geom_matid.copy(), model.mat_rgba.copy(), self.groups(model))
        geom_rgba, geom_matid, mat_rgba, groups = self._base
        model.geom_rgba[:] = geom_rgba
        model.geom_matid[:] = geom_matid
        model.mat_rgba[:] = mat_rgba
        colors = {}
        for name, gids in groups.items():
            rgb = rng.uniform(0.0, 1.0, size=3)
            colors[name] = tuple(float(c) for c in rgb)
            for g in gids:
                mat = geom_matid[g]
                if mat >= 0 and self.mode == "tint":
                    model.mat_rgba[mat, :3] = rgb
                else:
                    alpha = mat_rgba[mat, 3] if mat >= 0 else geom_rgba[g, 3]
                    model.geom_matid[g] = -1
                    model.geom_rgba[g, :3] = rgb
                    model.geom_rgba[g, 3] = alpha
        return colors


def _as_sigma(sigma, dim: int, dtype=torch.float32) -> torch.Tensor:
    s = torch.as_tensor(sigma, dtype=dtype)
    if s.ndim == 0:
        s = s.expand(dim)
    if s.shape != (dim,):
        raise ValueError(f"sigma must be a scalar or have shape ({dim},), got shape {tuple(s.shape)}")
    if (s < 0).any():
        raise ValueError(f"sigma must be >= 0, got {s.tolist()}")
    return s


class NoisyPolicy(TensorDictModuleBase):
    """Wrap a policy so that its actions get N(0, sigma^2) noise, then are clipped to [low, high].

    The returned tensordict holds the *noisy* action (the one executed), as suboptimal demos need.
    Works with a TensorDict policy (``policy(td) -> td`` writing ``action_key``, e.g. a scripted expert: the
    wrapper is then a TensorDict module with the policy's keys, so ``env.rollout(n, NoisyPolicy(expert, 0.1))``
    and torchrl collectors drive it) or an array policy (``policy(obs) -> np.ndarray``). Noise comes from a private
    generator seeded with ``seed``; :meth:`reset` restarts the wrapped policy and the noise stream together.

    Args:
        policy: the clean policy.
        sigma: noise std, a scalar or one value per action dim.

    Keyword Args:
        low, high: clip bounds (robosuite: -1, 1).
        seed: generator seed.
        action_key: the action entry of a TensorDict policy.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> zero = lambda td: td.set("action", torch.zeros(7))
        >>> noisy = NoisyPolicy(zero, sigma=0.1, seed=0)
        >>> out = noisy(TensorDict({}, []))
        >>> out["action"].shape, out["action"].dtype, bool(out["action"].abs().max() <= 1)
        (torch.Size([7]), torch.float32, True)
    """

    def __init__(self, policy: Callable, sigma, *, low: float = -1.0, high: float = 1.0, seed: int = 0, action_key="action"):
        super().__init__()
        if low >= high:
            raise ValueError(f"NoisyPolicy: low ({low}) must be < high ({high})")
        self.policy = policy
        self.sigma = sigma
        self.low, self.high = float(low), float(high)
        self.action_key = action_key
        self.in_keys = list(getattr(policy, "in_keys", []) or [])
        out = list(getattr(policy, "out_keys", []) or [])
        self.out_keys = out if action_key in out else out + [action_key]
        self.seed(seed)

    def seed(self, seed: int) -> None:
        """Restart the noise stream."""
        self.generator = torch.Generator().manual_seed(int(seed))

    def reset(self, seed: int | None = None) -> None:
        """Restart the wrapped policy (if it has ``reset``) and, with a ``seed``, the noise stream."""
        if hasattr(self.policy, "reset"):
            self.policy.reset(seed) if seed is not None else self.policy.reset()
        if seed is not None:
            self.seed(seed)

    def noise(self, shape, dtype=torch.float32) -> torch.Tensor:
        """One draw of the noise for an action of ``shape``."""
        sigma = _as_sigma(self.sigma, shape[-1])
        return torch.randn(shape, generator=self.generator, dtype=torch.float32).mul_(sigma).to(dtype)

    def forward(self, obs, *args, **kwargs):
        from tensordict import TensorDictBase

        out = self.policy(obs, *args, **kwargs)
        if isinstance(obs, TensorDictBase):
            td = out if out is not None else obs
            action = td.get(self.action_key)
            noisy = (action + self.noise(action.shape, action.dtype).to(action.device)).clamp_(self.low, self.high)
            td.set(self.action_key, noisy)
            return td
        action = np.asarray(out)
        noisy = action + self.noise(action.shape).numpy().astype(action.dtype)
        return np.clip(noisy, self.low, self.high)


class ActionNoise(Transform):
    """A torchrl Transform that adds N(0, sigma^2) to the action *sent to the env*, clipped to the action spec.

    It acts on the inverse (input) path, so the tensordict keeps the policy's clean action while the env
    executes the noisy one (use :class:`NoisyPolicy` to record the noisy action instead). Bounds default to
    the parent env's action spec. The noise comes from a private generator seeded with ``seed``
    (``TransformedEnv.set_seed`` does not reach transforms: call :meth:`seed` to restart the stream).

    Args:
        sigma: noise std, a scalar or one value per action dim.

    Keyword Args:
        seed: generator seed.
        low, high: clip bounds; default: the action spec's.
        action_key: the action entry.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = ActionNoise(0.5, seed=0, low=-1.0, high=1.0)
        >>> td = t.inv(TensorDict({"action": torch.zeros(3, 7)}, [3]))
        >>> td["action"].shape, bool(td["action"].abs().max() <= 1)
        (torch.Size([3, 7]), True)
    """

    def __init__(self, sigma, *, seed: int = 0, low=None, high=None, action_key="action"):
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        if np.ndim(sigma) == 0:
            _as_sigma(sigma, 1)
        self.sigma = sigma
        self.low, self.high = low, high
        self.seed(seed)

    def seed(self, seed: int) -> None:
        """Restart the noise stream."""
        self._seed = int(seed)
        self.generator = torch.Generator().manual_seed(self._seed)

    def _bounds(self, action: torch.Tensor):
        low, high = self.low, self.high
        if (low is None or high is None) and self.parent is not None:
            spec = self.parent.full_action_spec[self.in_keys_inv[0]]
            low = spec.space.low if low is None else low
            high = spec.space.high if high is None else high
        low = torch.as_tensor(-math.inf if low is None else low, dtype=action.dtype, device=action.device)
        high = torch.as_tensor(math.inf if high is None else high, dtype=action.dtype, device=action.device)
        return low, high

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        sigma = _as_sigma(self.sigma, action.shape[-1])
        noise = torch.randn(action.shape, generator=self.generator, dtype=torch.float32).mul_(sigma)
        low, high = self._bounds(action)
        return torch.clamp(action + noise.to(action.dtype).to(action.device), low, high)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(sigma={self.sigma}, seed={self._seed})"
