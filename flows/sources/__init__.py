"""Where sessions come from: the D435 and RealSense recordings (record, realsense), ROS bags, MCAP and TUM folders (ingest)."""

from matlens.flows.errors import SourceError
from matlens.schemas.topics import TRANSPORTS

# `record` writes compressed images by default (simulate and import: raw). On the demo drive and
# real TUM frames the eval figures do not move at JPEG quality 90 while the session shrinks to
# 0.2-0.4 of raw; the recorder keeps 30 fps with it. README "Image transport" has the figures.
RECORD_TRANSPORT = "compressed"


def check_transport(transport: str, jpeg_quality: int) -> None:
    """`--transport` and `--jpeg-quality` of simulate, record and import, checked before any work."""
    if transport not in TRANSPORTS:
        raise SourceError(f"--transport must be one of {', '.join(TRANSPORTS)}, not {transport!r}.")
    if isinstance(jpeg_quality, bool) or not isinstance(jpeg_quality, int) or not 1 <= jpeg_quality <= 100:
        raise SourceError(f"--jpeg-quality must be a whole number within [1, 100], not {jpeg_quality!r}.")
