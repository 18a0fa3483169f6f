"""OpenGL backend selection and render-context lifetime for MuJoCo-based envs.

Two problems this module solves, shared by :mod:`torchrl_skills.envs.robosuite` and the MetaWorld
(gymnasium) wrapper:

1. **Headless backend.** With no ``DISPLAY``, ``MUJOCO_GL=egl`` (and ``PYOPENGL_PLATFORM=egl``) must be
   set before ``mujoco`` / ``robosuite`` are imported. :func:`setup_gl_backend` does that unless the user
   chose a backend; :func:`check_gl_backend` raises an :class:`ImportError` naming the missing system
   library when the chosen backend cannot load.

2. **Several live envs in one process.** robosuite's ``MjRenderContext`` and gymnasium's
   ``OffScreenViewer`` make their OpenGL context current only once, when they are created, and free
   their MuJoCo GPU objects (``MjrContext.free()``) in *whatever* context is current. With two envs in a
   process, the second env's context stays current, so the first env renders with its own buffer ids
   inside the other env's context (wrong frames), and freeing one env deletes the other env's textures
   and framebuffers (garbage or black frames). Measured here with raw robosuite: a Lift env's 64x64
   agentview frame differs by a mean of 83/255 once a PickPlaceCan env exists, 114/255 after it is closed.

   :func:`guard_robosuite_context` / :func:`guard_gymnasium_viewer` fix this in place by switching the
   render object's class to a subclass that (a) makes its own context current before every render and
   read, and (b) frees its ``MjrContext`` *inside its own context* before destroying that context. The
   cost is one ``eglMakeCurrent`` per frame (not measurable next to a 10 ms llvmpipe frame). Every guarded
   context is tracked in a process-level registry; an ``atexit`` hook frees the live ones in reverse
   creation order *before* the EGL display is terminated, so the interpreter exits without EGL errors.

The "fast" render quality (:func:`set_fast_render_quality`) turns MSAA off (``vis.quality.offsamples = 0``,
which only takes effect when an ``MjrContext`` is created, so the context is rebuilt) and the reflection
pass off (``scn.flags[mjRND_REFLECTION] = 0``). A step with two 84x84 cameras drops from about 110 ms to
27 ms on this 2-core CPU (llvmpipe); frames differ by less than 1/255 on average.
"""
from __future__ import annotations

import atexit
import ctypes.util
import functools
import importlib.util
import logging
import os
import sys
import threading
import weakref
from typing import Any

__all__ = [
    "setup_gl_backend",
    "check_gl_backend",
    "guard_robosuite_context",
    "guard_gymnasium_viewer",
    "set_fast_render_quality",
    "live_render_contexts",
    "free_all_render_contexts",
]

log = logging.getLogger(__name__)

#: MUJOCO_GL value -> (system library that must be loadable, how to install it)
_BACKEND_LIBS = {
    "egl": ("EGL", "apt-get install libegl1 (NVIDIA: the driver's libEGL_nvidia; CPU: libegl-mesa0)"),
    "osmesa": ("OSMesa", "apt-get install libosmesa6"),
    "glfw": ("glfw", "apt-get install libglfw3 (and a DISPLAY)"),
    "glx": ("GL", "apt-get install libgl1 (and a DISPLAY)"),
}


def setup_gl_backend() -> str:
    """Pick a headless OpenGL backend before mujoco is imported.

    With no ``DISPLAY`` (and no ``WAYLAND_DISPLAY``) on Linux, sets ``MUJOCO_GL=egl`` unless the user set
    ``MUJOCO_GL`` already, and sets ``PYOPENGL_PLATFORM`` to match. robosuite reads the variable when it
    is imported and gymnasium when a viewer is made, so this must run before ``import robosuite``;
    importing :mod:`torchrl_skills.envs` runs it. (``mujoco.Renderer`` fixes its backend when
    ``mujoco.gl_context`` is imported, which ``import torchrl.envs`` already does.)

    Returns:
        the ``MUJOCO_GL`` value in effect (``""`` when mujoco picks its default).

    Examples:
        >>> backend = setup_gl_backend()
        >>> isinstance(backend, str)
        True
    """
    headless = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if headless and "MUJOCO_GL" not in os.environ:
        if "robosuite.utils.binding_utils" in sys.modules:
            log.warning("MUJOCO_GL set to 'egl' after robosuite was imported; set it before importing robosuite.")
        os.environ["MUJOCO_GL"] = "egl"
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    # PyOpenGL announces "No OpenGL_accelerate module loaded" at INFO on every process start
    logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)
    if backend in ("egl", "osmesa") and "PYOPENGL_PLATFORM" not in os.environ:
        os.environ["PYOPENGL_PLATFORM"] = backend
    return backend


def check_gl_backend() -> str:
    """Check that the chosen OpenGL backend's system library can be found.

    Returns:
        the backend name (``MUJOCO_GL``).

    Raises:
        ImportError: the backend's library (``libEGL``, ``libOSMesa``, ...) is missing; the message says
            which one and how to install it, or to use an env without cameras (``cameras=()``).
    """
    backend = setup_gl_backend()
    if backend in _BACKEND_LIBS:
        lib, how = _BACKEND_LIBS[backend]
        if ctypes.util.find_library(lib) is None:
            raise ImportError(
                f"MUJOCO_GL={backend!r} needs the system library lib{lib}, which was not found. "
                f"Install it ({how}), set MUJOCO_GL to another backend (egl, osmesa, glfw), "
                "or build the env with cameras=() for a state-only env that never renders."
            )
        if backend in ("egl", "osmesa") and importlib.util.find_spec("OpenGL") is None:
            raise ImportError(f"MUJOCO_GL={backend!r} needs PyOpenGL: pip install PyOpenGL")
    return backend


# --------------------------------------------------------------------------- registry
_lock = threading.Lock()
#: id -> weakref of every guarded render object that still owns a GL context (creation order).
_live: dict[int, weakref.ref] = {}
_atexit_registered = False


def _track(obj: Any) -> None:
    global _atexit_registered
    with _lock:
        _live[id(obj)] = weakref.ref(obj)
        # atexit runs last-registered first; the EGL modules register eglTerminate when their first
        # display is made, possibly after us: re-register so we always run before they terminate.
        if _atexit_registered:
            atexit.unregister(free_all_render_contexts)
        atexit.register(free_all_render_contexts)
        _atexit_registered = True


def _untrack(obj: Any) -> None:
    with _lock:
        _live.pop(id(obj), None)


def live_render_contexts() -> int:
    """Number of guarded render contexts still holding GL resources in this process.

    Examples:
        >>> live_render_contexts() >= 0
        True
    """
    with _lock:
        return sum(1 for ref in _live.values() if ref() is not None)


def free_all_render_contexts() -> None:
    """Free every live guarded render context, newest first (runs at interpreter exit)."""
    with _lock:
        refs = list(_live.values())[::-1]
    for ref in refs:
        obj = ref()
        if obj is not None:
            obj._guarded_free()


# --------------------------------------------------------------------------- quality
def set_fast_render_quality(model, scene=None) -> None:
    """Turn MSAA (``model.vis.quality.offsamples = 0``) and reflections (``scene.flags``) off.

    ``offsamples`` is read when an ``MjrContext`` is created: set it before creating one, or rebuild the
    context (the guard functions below do it with ``fast=True``).

    Args:
        model: a ``mujoco.MjModel`` (or robosuite's wrapper of one).
        scene: an optional ``mujoco.MjvScene`` whose reflection pass is turned off.
    """
    import mujoco

    model.vis.quality.offsamples = 0
    if scene is not None:
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


def _adopt(obj: Any, cls: type) -> None:
    """Give ``obj`` the guarded subclass ``cls`` (in place) and track it for :func:`free_all_render_contexts`."""
    if type(obj) is not cls:
        obj.__class__ = cls
        _track(obj)


def _free_in_own_context(obj: Any, gl_ctx_attr: str, what: str) -> None:
    """Free ``obj``'s ``MjrContext`` (``obj.con``) and GL context (``obj.<gl_ctx_attr>``) inside that context.

    Safe to call twice and from ``__del__`` / atexit: never raises (a failure is logged at debug level).
    """
    gl_ctx = obj.__dict__.get(gl_ctx_attr)
    if gl_ctx is None or not getattr(gl_ctx, "_context", None):
        _untrack(obj)
        return
    try:
        gl_ctx.make_current()
        con = obj.__dict__.get("con")
        if con is not None:
            con.free()
        gl_ctx.free()
    except Exception as err:  # noqa: BLE001 - GL teardown must never raise out of __del__/atexit
        log.debug("freeing a %s render context failed: %r", what, err)
    finally:
        _untrack(obj)


# --------------------------------------------------------------------------- robosuite
@functools.cache
def _robosuite_guarded_class():
    """The guarded subclass, made once (its base class is imported only when first needed)."""
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    class GuardedMjRenderContext(MjRenderContextOffscreen):
        """robosuite render context that renders and frees inside its own GL context."""

        def render(self, *args, **kwargs):
            self.gl_ctx.make_current()
            return super().render(*args, **kwargs)

        def read_pixels(self, *args, **kwargs):
            self.gl_ctx.make_current()
            return super().read_pixels(*args, **kwargs)

        def upload_texture(self, tex_id):
            self.gl_ctx.make_current()
            return super().upload_texture(tex_id)

        def _guarded_free(self):
            _free_in_own_context(self, "gl_ctx", "robosuite")

        def __del__(self):
            self._guarded_free()

    return GuardedMjRenderContext


def guard_robosuite_context(sim, *, fast: bool = True):
    """Make ``sim``'s offscreen render context safe next to other live envs (in place).

    Args:
        sim: a robosuite ``MjSim`` whose ``_render_context_offscreen`` exists.

    Keyword Args:
        fast (bool): also switch to the fast render quality (MSAA and reflections off); the ``MjrContext``
            is rebuilt so that ``offsamples = 0`` takes effect.

    Returns:
        the guarded context, or ``None`` when ``sim`` has no offscreen context (state-only env).
    """
    ctx = getattr(sim, "_render_context_offscreen", None)
    if ctx is None:
        return None
    _adopt(ctx, _robosuite_guarded_class())
    if fast:
        import mujoco

        ctx.gl_ctx.make_current()
        if sim.model.vis.quality.offsamples != 0:
            sim.model.vis.quality.offsamples = 0
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return ctx


# --------------------------------------------------------------------------- gymnasium
@functools.cache
def _gym_guarded_class():
    """The guarded subclass, made once (its base class is imported only when first needed)."""
    from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

    class GuardedOffScreenViewer(OffScreenViewer):
        """gymnasium offscreen viewer that renders and frees inside its own GL context."""

        def render(self, *args, **kwargs):
            self.opengl_context.make_current()
            return super().render(*args, **kwargs)

        def _guarded_free(self):
            _free_in_own_context(self, "opengl_context", "gymnasium")

        def free(self):
            self._guarded_free()

        def close(self):
            # gymnasium's close() also calls glfw.terminate(), which is wrong for EGL/OSMesa and harmless to skip
            self._guarded_free()

        def __del__(self):
            self._guarded_free()

    return GuardedOffScreenViewer


def guard_gymnasium_viewer(viewer, *, fast: bool = True):
    """Make a gymnasium ``OffScreenViewer`` safe next to other live envs (in place).

    Call it on ``env.mujoco_renderer._get_viewer("rgb_array")`` right after the viewer is created.

    Keyword Args:
        fast (bool): also switch to the fast render quality (MSAA and reflections off; the ``MjrContext``
            is rebuilt). Shadows are left as they are; MetaWorld callers may turn them off too
            (``viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0``).

    Returns:
        the guarded viewer.
    """
    _adopt(viewer, _gym_guarded_class())
    if fast:
        import mujoco

        viewer.opengl_context.make_current()
        if viewer.model.vis.quality.offsamples != 0:
            viewer.model.vis.quality.offsamples = 0
            viewer.con.free()
            viewer.con = mujoco.MjrContext(viewer.model, mujoco.mjtFontScale.mjFONTSCALE_150)
            viewer._set_mujoco_buffer()
        viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return viewer
