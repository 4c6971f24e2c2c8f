"""The Python API: ``prago_cli.run(images, boxes, config)`` -> :class:`RunOutput` with ``pycolmap.Reconstruction`` s.

    import prago_cli
    from prago_cli.config import RunConfig

    cfg = RunConfig(seed=0).replace(cameras={"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)})
    out = prago_cli.run("examples/tum_fr3_office/images", "examples/tum_fr3_office/boxes.json", cfg)
    rec = out.reconstructions[0]          # the largest model
    out.write("sparse")                   # what `prago run -o sparse` writes

Errors are :class:`~prago_cli.errors.PragoError` subclasses (their ``exit_code`` is the command line's).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from prago_cli.config import RunConfig, from_dict
from prago_cli.types import RunResult


@dataclass
class RunOutput:
    """A finished run: the stages' data (``result``), one ``pycolmap.Reconstruction`` per model (largest first)
    and the JSON-ready account that ``prago_run.json`` holds (``summary``)."""

    result: RunResult
    reconstructions: list[Any]
    summary: dict[str, Any] = field(default_factory=dict)

    def write(self, output: str | Path, output_format: str = "bin", overwrite: bool = False, database: str | Path | None = None) -> list[Path]:
        """Write ``OUT/0``, ``OUT/1``, ... and ``OUT/prago_run.json`` atomically (and a COLMAP database), as
        ``prago run`` does. Raises :class:`~prago_cli.errors.OutputExistsError` unless ``overwrite``."""
        from prago_cli.errors import OutputExistsError
        from prago_cli.io.colmap_model import write_models
        from prago_cli.report import run_summary

        output = Path(output)
        if output.exists() and not overwrite:
            raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=output)
        paths = [output / str(k) for k in range(len(self.reconstructions))]
        self.summary = run_summary(self.result, paths, argv=self.summary.get("command"))
        if database is not None:
            from prago_cli.io.colmap_db import write_database

            write_database(Path(database), self.result, overwrite=overwrite)
            self.summary["database"] = str(database)
        return write_models(output, self.reconstructions, self.summary, output_format=output_format, overwrite=overwrite)


def run(
    images: str | Path,
    boxes: str | Path,
    config: RunConfig | dict | None = None,
    *,
    progress: Callable[[str, int, int], None] | None = None,
    preload=None,
) -> RunOutput:
    """Reconstruct the images in the folder ``images`` with the objectness boxes of ``boxes``.

    Args:
        config: a :class:`~prago_cli.config.RunConfig`, a dict in ``prago_run.json``'s ``config`` form, or None
            for the defaults.
        progress: optional ``progress(stage, done, total)`` callback.
        preload: the networks already loading (:func:`prago_cli.networks.worker.start_loading`), else started here.

    Returns:
        :class:`RunOutput`; nothing is written until :meth:`RunOutput.write`.
    """
    from prago_cli.io.colmap_model import model_to_reconstruction
    from prago_cli.pipeline import run as run_pipeline
    from prago_cli.report import run_summary

    cfg = config if isinstance(config, RunConfig) else (from_dict(config) if config is not None else RunConfig())
    result = run_pipeline(Path(images), Path(boxes), cfg, progress=progress, preload=preload)
    recs = [model_to_reconstruction(m, result.images, result.cameras, result.features) for m in result.models]
    return RunOutput(result=result, reconstructions=recs, summary=run_summary(result))
