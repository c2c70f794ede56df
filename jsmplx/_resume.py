"""Resume that never keeps a stale result: the fingerprint of a person's fit.

A person's done-marker (:func:`jsmplx._write.write_person_result`) records two digests:

* ``inputs``: the content of its keypoint file, its person index and the image size ``(W, H)``
  the fit used (read from the image, else ``--image-size``);
* ``settings``: everything else that changes the result — the fit configuration (every field of
  :class:`~jsmplx._config.FitConfig` but ``batch_size``, so the focal length, the schedule, the
  body-model options), the body-model file of the person's gender (its content), the VPoser
  checkpoint (its content; the shipped demo prior when none is given), the fitting engine, and
  the output options that change the written files (mesh convention, vertices, PLY, render).

``batch_size`` is left out on purpose: it only groups persons into compiled batches, so a run
resumed with another batch size keeps what is done. A re-run refits a person whose recorded
digests differ from the current ones, or whose marker predates fingerprints (``unrecorded``),
and counts why in ``summary.json`` (``persons.refit_changed``).
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping
from typing import Any

from ._config import FitConfig
from ._data import PersonRow
from ._write import file_digest, json_digest, path_digest

__all__ = ["REFIT_REASONS", "Fingerprints", "engine_id", "stale_reasons"]

REFIT_REASONS = ("inputs", "settings", "unrecorded")
"""Why a person with complete outputs is refitted (keys of ``persons.refit_changed``)."""

_OUTPUT_OPTIONS = ("mesh_convention", "save_vertices", "write_ply", "render")


def engine_id(factory: Any) -> str:
    """``module:qualname`` naming an engine factory (a function, a class or an instance)."""
    obj = factory if hasattr(factory, "__qualname__") else type(factory)
    return f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', repr(obj))}"


def _model_digest(model_folder: pathlib.Path | None, gender: str) -> str:
    """Digest of the body-model file the engine loads for ``gender``."""
    if model_folder is None:
        from .synthetic import GENERATOR_VERSION

        return f"embedded procedural body, generator {GENERATOR_VERSION}"
    from ._model import ModelFileError, _resolve_path

    try:
        return file_digest(_resolve_path(model_folder, gender, "smplx"))
    except (ModelFileError, OSError):
        return f"missing:{model_folder}:{gender}"


def _prior_digest(config: FitConfig, vposer_ckpt: pathlib.Path | None) -> str:
    """Digest of the VPoser weights the engine loads (none when VPoser is off)."""
    if not config.use_vposer:
        return "no vposer"
    if vposer_ckpt is None:
        from .vposer import demo_path

        return file_digest(demo_path())
    try:
        return path_digest(vposer_ckpt)
    except OSError:
        return f"unreadable:{vposer_ckpt}"


class Fingerprints:
    """The current fingerprint of each person of one run (digests memoised per file / gender).

    ``options`` is the run's :class:`~jsmplx._pipeline.RunOptions` (its model, checkpoint and
    output options are read); ``engine`` names the fitting engine (:func:`engine_id`).
    """

    def __init__(self, config: FitConfig, options: Any, engine: str) -> None:
        cfg = config.to_dict()
        cfg.pop("batch_size", None)
        self._common = {
            "config": cfg,
            "engine": engine,
            "prior": _prior_digest(config, options.vposer_ckpt),
            "outputs": {k: getattr(options, k) for k in _OUTPUT_OPTIONS},
        }
        self._model_folder = options.model_folder
        self._settings: dict[str, str] = {}
        self._files: dict[pathlib.Path, str] = {}

    def settings(self, gender: str) -> str:
        """Digest of the settings of a person fitted with the ``gender`` body model."""
        if gender not in self._settings:
            model = _model_digest(self._model_folder, gender)
            self._settings[gender] = json_digest({**self._common, "gender": gender, "model": model})
        return self._settings[gender]

    def inputs(self, row: PersonRow) -> str:
        """Digest of a person's inputs: keypoint file content, person index, image size."""
        path = pathlib.Path(row.keypoint_path)
        if path not in self._files:
            try:
                self._files[path] = file_digest(path)
            except OSError:
                self._files[path] = f"unreadable:{path}"
        size = [int(x) for x in row.image_size]
        return json_digest({"keypoints": self._files[path], "person": row.person, "size": size})

    def of(self, row: PersonRow) -> dict[str, str]:
        """``{"inputs": ..., "settings": ...}`` of ``row`` (what its done-marker records)."""
        return {"inputs": self.inputs(row), "settings": self.settings(row.gender)}


def stale_reasons(marker: Mapping[str, Any], current: Mapping[str, str]) -> list[str]:
    """Why the result a done-marker describes is stale against ``current`` (``[]``: it is
    current): ``"inputs"`` and/or ``"settings"`` whose digests differ, or ``"unrecorded"``
    for a marker without a fingerprint."""
    recorded = marker.get("fingerprint")
    if not isinstance(recorded, Mapping):
        return ["unrecorded"]
    return [k for k in ("inputs", "settings") if recorded.get(k) != current[k]]
