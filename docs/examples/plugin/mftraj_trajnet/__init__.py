"""The ``trajnet`` dataset's registry entry: what mftraj reads while it imports its ``config``.

This module imports nothing of mftraj but :mod:`mftraj.config` (the entry point is loaded while
that module is being imported, in every process that imports mftraj: pool workers and Ray tasks
included); the adapter, the generator and the manifest are named by module, loaded when used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from mftraj.config import DatasetSpec, check_fields, option


@dataclass(frozen=True)
class TrajnetOptions:
    """The format's own options; mftraj makes each field a command-line option of ``preprocess``,
    ``check`` and ``run`` (``--trajnet-frame-step``), records it and puts it in the parse key.
    Prefixed with the dataset's name, as another dataset's (or mftraj's) option of the same name
    would be left out."""

    SECTION: ClassVar[str] = "trajnet"

    trajnet_frame_step: int = option(10, "frame ids per annotated step (ETH/UCY: every 10th video frame, 0.4 s)",
                                     ge=1)
    trajnet_scale: float = option(1.0, "metres per unit of the files' x and y", gt=0)

    def __post_init__(self) -> None:
        check_fields(self)


# scenario=None: recordings, sampled at every frame as mftraj's highway protocol does (docs/samples.md)
DATASET = DatasetSpec(
    aliases=("eth-ucy",),
    options=TrajnetOptions,
    adapter="mftraj_trajnet.adapter",
    manifest="mftraj_trajnet:manifest.json",
    synth="mftraj_trajnet.synth:write",
)
