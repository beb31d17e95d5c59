"""The one builder of a daemon run from a config: the pipeline's stages (``from_config``), the
link with its signing and traffic log, and the :class:`~qst_mav.daemon.core.Daemon` over them.
Shared by ``qst-mav run``, ``qst-mav demo``, the benchmarks and the tests."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qst_mav.control.factory import reference_from_config
from qst_mav.daemon.core import Daemon, DaemonOptions
from qst_mav.daemon.process import SignalStop
from qst_mav.link import Link
from qst_mav.pipeline import ControlPipeline

if TYPE_CHECKING:
    from qst_mav.config import Config

log = logging.getLogger("qst_mav.daemon")


def build(
    cfg: Config,
    *,
    connect: str,
    backend: str,
    reference_spec: str,
    signing_key_path: str | None,
    log_dir: Path | None,
) -> tuple[Link, ControlPipeline]:
    """The link and the pipeline for one run (``log_dir``: the link's ``traffic.tlog``)."""
    from qst_mav.link import open_link
    from qst_mav.signing import open_signing

    reference = reference_from_config(reference_spec, cfg)
    pipeline = ControlPipeline.from_config(cfg, reference)
    key = open_signing(signing_key_path, "daemon") if signing_key_path else None
    tlog = log_dir / "traffic.tlog" if log_dir is not None else None
    link = open_link(
        backend,
        connect,
        baud=cfg.link.baud,
        source_system=cfg.link.source_system,
        source_component=cfg.link.source_component,
        target_system=cfg.link.target_system,
        signing_key=key,
        tlog_path=tlog,
        gcs_systems=cfg.link.gcs_systems,
    )
    return link, pipeline


def build_daemon(
    cfg: Config,
    *,
    connect: str,
    options: DaemonOptions,
    backend: str = "pymavlink",
    reference_spec: str = "hold",
    signing_key_path: str | None = None,
) -> Daemon:
    """A daemon ready to :meth:`~Daemon.run`: link and pipeline from :func:`build` (traffic
    log in ``options.log_dir``), then the daemon over them. Raises LinkError, ValueError."""
    if options.log_dir is not None:
        options.log_dir.mkdir(parents=True, exist_ok=True)
    link, pipeline = build(
        cfg,
        connect=connect,
        backend=backend,
        reference_spec=reference_spec,
        signing_key_path=signing_key_path,
        log_dir=options.log_dir,
    )
    return Daemon(cfg, link, pipeline, options)


def run_daemon(
    cfg: Config,
    *,
    connect: str,
    backend: str = "pymavlink",
    reference_spec: str = "hold",
    signing_key_path: str | None = None,
    handle_signals: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """One daemon run from start to summary; ``options``: :class:`DaemonOptions`' fields
    (raises LinkError, ValueError, OSError)."""
    daemon = build_daemon(
        cfg,
        connect=connect,
        options=DaemonOptions(**options),
        backend=backend,
        reference_spec=reference_spec,
        signing_key_path=signing_key_path,
    )
    log.info(
        "qst-mav run: %s (controller %s) over %s (%s), reference %s, signing %s",
        cfg.source,
        cfg.controller.kind,
        connect,
        backend,
        reference_spec,
        "on" if signing_key_path else "off",
    )
    if handle_signals:
        with SignalStop(daemon):
            summary = daemon.run()
    else:
        summary = daemon.run()
    extra = ", ".join(f"{k} {v}" for k, v in sorted(daemon.rejected_by_reason.items()))
    if extra:
        log.info("rejected samples by reason: %s", extra)
    return summary
