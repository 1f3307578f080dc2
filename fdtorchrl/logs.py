"""Console hygiene for scripts: keep torchrl's per-env INFO lines and known third-party warnings out."""

from __future__ import annotations

import logging
import warnings


def quiet_logs() -> None:
    """Raise torchrl's logger to WARNING and silence two warnings every MetaWorld run repeats."""
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*(Nested TransformedEnvs|Constant\\(s\\) may be too high).*")
