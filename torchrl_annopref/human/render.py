"""Frames for the labelling app: pluggable renderers and an on-disk frame cache.

A *renderer* is any callable ``renderer(render_info, segment)`` returning an
iterable of ``[H, W, 3]`` uint8 frames, one per step, where ``render_info``
is the query's render spec (``{"env_name": ..., "fps": ...}``) and
``segment`` one segment's TensorDict ``[T]`` (``observation``, ``action``,
``physics``, ...). :class:`DMCRenderer` replays dm_control physics states;
tests pass a fake one.

:class:`FrameCache` renders each query once, in a single background thread
(an OpenGL context belongs to the thread that made it), into
``RUN_DIR/human/frames/<query id>/`` as JPEG files, segment by segment
interleaved step by step so both clips fill in together. It pre-renders
the next pending queries while the person labels the current one.
"""

from __future__ import annotations

import io
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_annopref.human.queue import QUERY_ID_RE, SEGMENTS, QueryQueue

__all__ = ["DMCRenderer", "FrameCache", "Renderer", "encode_jpeg"]

log = logging.getLogger(__name__)

Renderer = Callable[[dict, object], Iterable[np.ndarray]]


def encode_jpeg(frame: np.ndarray, quality: int = 85) -> bytes:
    from PIL import Image

    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"a frame must be [H, W, 3] uint8, got {frame.shape} {frame.dtype}.")
    out = io.BytesIO()
    Image.fromarray(frame).save(out, format="JPEG", quality=quality)
    return out.getvalue()


class DMCRenderer:
    """Renders a dm_control suite segment by replaying ``("segment_i","physics")``.

    ``render_info["env_name"]`` is ``"domain-task"`` (or ``"domain/task"``),
    e.g. ``"walker-walk"``; each step's state is ``physics.get_state()`` as
    recorded by the trainer. Set ``MUJOCO_GL`` before the first call
    (``osmesa`` on CPU, ``egl`` on a GPU); the environments are made lazily,
    in the calling (render) thread, and kept per name.

    Args:
        width, height: frame size in pixels (default 240 x 240).
        camera_id: the MuJoCo camera (DMC's tracking camera is 0 for walker, cheetah, hopper).
        fast: turn off shadows, reflections and the skybox (default True): about 8 ms a
            240x240 frame with osmesa on a 2-core CPU instead of about 40 ms, and the
            bodies read the same.
    """

    def __init__(self, width: int = 240, height: int = 240, camera_id: int | str = 0, *, fast: bool = True):
        self.width, self.height, self.camera_id, self.fast = int(width), int(height), camera_id, bool(fast)
        self._envs: dict[str, Any] = {}  # dm_control environments and cameras (untyped)
        self._cameras: dict[str, Any] = {}

    def _physics(self, env_name: str):
        if env_name not in self._envs:
            from dm_control import suite

            domain, sep, task = env_name.replace("/", "-").partition("-")
            if not sep or (domain, task) not in suite.ALL_TASKS:
                raise ValueError(f"unknown dm_control suite task {env_name!r}; use 'domain-task', e.g. 'walker-walk'.")
            self._envs[env_name] = suite.load(domain, task)
        return self._envs[env_name].physics

    def __call__(self, render_info: dict, segment) -> Iterable[np.ndarray]:
        env_name = render_info.get("env_name")
        if not env_name:
            raise ValueError("the query has no env_name: publish it with QueryQueue(..., env_name='walker-walk').")
        states = segment.get("physics", None)
        if states is None:
            raise ValueError("DMCRenderer needs ('segment_i', 'physics') [T, P]: physics.get_state() per step.")
        physics = self._physics(env_name)
        camera = self._camera(env_name, physics)
        states = states.detach().cpu().double().numpy()
        if states.shape[-1] != physics.get_state().shape[0]:
            raise ValueError(
                f"physics states have {states.shape[-1]} entries, {env_name} expects {physics.get_state().shape[0]}."
            )
        for state in states:
            physics.set_state(state)
            physics.forward()
            camera.update()
            yield np.ascontiguousarray(camera.render())

    def _camera(self, env_name: str, physics):
        if env_name not in self._cameras:
            from dm_control.mujoco import Camera
            from dm_control.mujoco.wrapper.mjbindings import enums

            camera = Camera(physics, self.height, self.width, camera_id=self.camera_id)
            if self.fast:
                for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
                    camera.scene.flags[getattr(enums.mjtRndFlag, flag)] = 0
            self._cameras[env_name] = camera
        return self._cameras[env_name]

    def close(self) -> None:
        for env in self._envs.values():
            try:
                env.close()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
        self._envs.clear()
        self._cameras.clear()


class FrameCache:
    """Renders queries once into ``RUN_DIR/human/frames/`` and serves the files.

    Args:
        queue: the run's :class:`QueryQueue`.
        renderer: a renderer callable (see the module doc).

    Keyword Args:
        prerender: how many pending queries to render ahead (default 4; 0 renders only on request).
        quality: JPEG quality.
        poll_interval: seconds between looks for newly published queries.
    """

    def __init__(
        self,
        queue: QueryQueue,
        renderer: Renderer,
        *,
        prerender: int = 4,
        quality: int = 85,
        poll_interval: float = 1.0,
    ):
        self.queue = queue
        self.renderer = renderer
        self.prerender = int(prerender)
        self.quality = int(quality)
        self.poll_interval = float(poll_interval)
        self.root = queue.dir / "frames"
        self.root.mkdir(parents=True, exist_ok=True)
        self._cv = threading.Condition()
        self._wanted: list[str] = []  # requested first, most recent first
        self._progress: dict[str, int] = {}  # frames written per query (both segments)
        self._errors: dict[str, str] = {}
        self._stop = False
        self._thread: threading.Thread | None = None

    # -- paths: only ever built from a validated id and integers ----------------------
    def _dir(self, qid: str) -> Path:
        if not QUERY_ID_RE.match(qid):
            raise KeyError(qid)
        return self.root / qid

    def _frame(self, qid: str, seg: int, t: int) -> Path:
        return self._dir(qid) / f"s{int(seg)}_{int(t):04d}.jpg"

    def is_done(self, qid: str) -> bool:
        return (self._dir(qid) / "done.json").exists()

    def ready(self, qid: str, length: int) -> int:
        """How many steps of both clips are on disk (0..T)."""
        if self.is_done(qid):
            return length
        with self._cv:
            progress = self._progress.get(qid)
        if progress is not None:
            return progress // 2
        # Not rendered by this process (yet): frames another run of the app wrote, in step order.
        both = (t for t in range(length) if not (self._frame(qid, 0, t).exists() and self._frame(qid, 1, t).exists()))
        return next(both, length)

    def error(self, qid: str) -> str | None:
        with self._cv:
            return self._errors.get(qid)

    # -- thread ------------------------------------------------------------------------
    def start(self) -> FrameCache:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="annopref-render", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        close = getattr(self.renderer, "close", None)
        if callable(close):
            close()

    def request(self, qid: str) -> None:
        """Puts ``qid`` first in line (no-op when rendered)."""
        if self.is_done(qid):
            return
        with self._cv:
            if qid in self._wanted:
                self._wanted.remove(qid)
            self._wanted.insert(0, qid)
            self._cv.notify_all()
        self.start()

    def frame_path(self, qid: str, seg: int, t: int, *, timeout: float = 30.0) -> Path:
        """The JPEG of step ``t`` of segment ``seg``, rendering it first if needed.

        Raises ``TimeoutError`` if not ready in ``timeout`` s, ``RuntimeError`` if rendering failed.
        """
        path = self._frame(qid, seg, t)
        if path.exists():
            return path
        self.request(qid)
        deadline = time.monotonic() + timeout
        with self._cv:
            while not path.exists():
                if qid in self._errors:
                    raise RuntimeError(self._errors[qid])
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"frame {t} of segment {seg} of {qid} not rendered in {timeout} s.")
                self._cv.wait(min(left, 0.5))
        return path

    def _next(self) -> str | None:
        with self._cv:
            while self._wanted:
                qid = self._wanted.pop(0)
                if not self.is_done(qid) and qid not in self._errors:
                    return qid
        if self.prerender > 0:
            for qid in self.queue.pending_ids(limit=self.prerender):
                if not self.is_done(qid) and qid not in self._errors:
                    return qid
        return None

    def _run(self) -> None:
        while True:
            with self._cv:
                if self._stop:
                    return
            try:
                qid = self._next()
            except Exception:  # e.g. the database briefly locked
                log.exception("frame cache: could not list pending queries")
                qid = None
            if qid is None:
                with self._cv:
                    if not self._stop and not self._wanted:
                        self._cv.wait(self.poll_interval)
                continue
            try:
                self._render(qid)
            except Exception as err:  # reported to the page, the thread goes on
                log.exception("rendering query %s failed", qid)
                with self._cv:
                    self._errors[qid] = f"rendering failed: {type(err).__name__}: {err}"
                    self._cv.notify_all()

    def _render(self, qid: str) -> None:
        query = self.queue.get(qid)
        if query is None:
            raise KeyError(f"unknown query {qid}")
        folder = self._dir(qid)
        folder.mkdir(parents=True, exist_ok=True)
        T = query["length"]
        iters = [iter(self.renderer(query["render"], query["data"][seg])) for seg in SEGMENTS]
        size = None
        t0 = time.monotonic()
        for t in range(T):
            for seg, it in enumerate(iters):
                path = self._frame(qid, seg, t)
                frame = next(it, None)
                if frame is None:
                    raise ValueError(f"the renderer gave {t} frames for segment {seg}, expected {T}.")
                if not path.exists():
                    tmp = path.with_suffix(".tmp")
                    tmp.write_bytes(encode_jpeg(frame, self.quality))
                    os.replace(tmp, path)
                size = frame.shape[:2]
                with self._cv:
                    self._progress[qid] = 2 * t + seg + 1
                    self._cv.notify_all()
                if self._stop:
                    return
        assert size is not None, "a query has at least one step"
        meta = {"length": T, "height": int(size[0]), "width": int(size[1]), "seconds": time.monotonic() - t0}
        (folder / "done.json").write_text(json.dumps(meta))
        with self._cv:
            self._cv.notify_all()
