"""Check demo datasets in full: every leaf against the metadata and its stored checksum.

``torchrl-skills verify DIR [DIR ...]`` (or ``paths=[DIR,...]``) opens each dataset as
:meth:`~torchrl_skills.data.DemoDataset.open` does (leaf files present, of the schema's size, dtype and shape; the
episode table lined up with the data), then recomputes each leaf's xxh3 checksum and compares it with the one
:meth:`~torchrl_skills.data.DemoWriter.close` stored. The first problem is reported as a one-line error naming the
file and how to fix it (exit status 2). A dataset written before checksums existed is refused (its bytes cannot be
checked) until ``torchrl-skills verify --add-checksums DIR`` records its current content as the reference.
"""
from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["VerifyConfig", "PRESETS", "main"]

#: the example of ``torchrl-skills verify --help``
EXAMPLE = "runs/skills/demos runs/data/shift-cpu/metaworld/demos-0123abcd"


@dataclass
class VerifyConfig:
    """Which datasets to check."""

    #: dataset directories (``torchrl-skills verify DIR ...`` fills it)
    paths: list[str] = field(default_factory=list)
    #: record the checksums of datasets that have none (written before they existed) instead of refusing them
    #: (``torchrl-skills verify --add-checksums DIR``)
    add_checksums: bool = False

    def __post_init__(self):
        if not self.paths:
            raise ValueError("verify: give at least one dataset directory: torchrl-skills verify DIR [DIR ...]")


def _default() -> VerifyConfig:
    """No settings: the dataset directories come from the command line."""
    cfg = VerifyConfig.__new__(VerifyConfig)  # no paths yet: the command line gives them
    cfg.paths = []
    cfg.add_checksums = False
    return cfg


PRESETS = {"smoke": _default, "cpu": _default, "paper": _default}


def main(cfg: VerifyConfig) -> dict:
    """Verify every dataset of ``cfg.paths``; returns one report per dataset (raises on the first problem)."""
    from torchrl_skills.data.integrity import add_checksums, verify
    from torchrl_skills.utils.run import progress

    if not cfg.paths:
        raise ValueError("verify: give at least one dataset directory: torchrl-skills verify DIR [DIR ...]")
    reports = []
    for p in progress(cfg.paths, desc="verify", disable=True if len(cfg.paths) < 3 else None):
        added = add_checksums(p)["added"] if cfg.add_checksums else False
        reports.append(verify(p) | {"checksums_added": added})
    return {"datasets": reports, "ok": all(r["ok"] for r in reports),
            "gigabytes": sum(r["bytes"] for r in reports) / 1e9,
            "seconds": sum(r["seconds"] for r in reports)}
