"""The console's own settings (no server imports: recipes read them without the ``console`` extra)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass
class ConsoleConfig:
    """Settings of the browser operator console (``--console.NAME VALUE`` on the command line).

    Attributes:
        host: address the server binds (default: this machine only; reach it over an SSH tunnel).
        port: TCP port (0: any free port; the URL printed at start names it).
        control_hz: env steps per second while the session runs (real time, not as fast as possible).
        render_size: side in pixels of the rendered square frame.
        camera: the MuJoCo camera the frame is rendered from (``None``: MetaWorld's ``corner2``,
            robosuite's ``frontview``, else the free camera).
        deadman_s: seconds without input, while the person is in control, before the deadman rule applies.
        on_deadman: ``"hand_back"`` (the policy resumes) or ``"pause"`` (keep control, command zero motion).
        speed: the fraction of its action dim's range, from rest to the bound, a key commands
            (:func:`~fdtorchrl.operators.teleop.keymap`).
        jpeg_quality: quality of the frames sent to the page (1-95).
    """

    host: str = "127.0.0.1"
    port: int = 8765
    control_hz: float = 10.0
    render_size: int = 128
    camera: str | None = None
    deadman_s: float = 1.0
    on_deadman: str = "hand_back"
    speed: float = 1.0
    jpeg_quality: int = 80

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ValueError(f"console port must be in 0..65535, got {self.port}")
        if not self.control_hz > 0:
            raise ValueError(f"console control_hz must be > 0, got {self.control_hz}")
        if not 16 <= self.render_size <= 1024:
            raise ValueError(f"console render_size must be in 16..1024 pixels, got {self.render_size}")
        if self.on_deadman not in ("hand_back", "pause"):
            raise ValueError(f"console on_deadman must be 'hand_back' or 'pause', got {self.on_deadman!r}")
        if not self.deadman_s > 0:
            raise ValueError(f"console deadman_s must be > 0, got {self.deadman_s}")
        if not 0 < self.speed <= 1:
            raise ValueError(f"console speed must be in (0, 1] (a fraction of each action dim's range), got {self.speed}")
        if not 1 <= self.jpeg_quality <= 95:
            raise ValueError(f"console jpeg_quality must be in 1..95, got {self.jpeg_quality}")


def split_console_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """``(the rest of argv, its --console.NAME [VALUE] options with the prefix dropped)``."""
    rest, console, tokens = [], [], list(argv)
    while tokens:
        token = tokens.pop(0)
        if not token.startswith("--console."):
            rest.append(token)
            continue
        console.append("--" + token[len("--console.") :])
        if "=" not in token and tokens and not tokens[0].startswith("--"):
            console.append(tokens.pop(0))
    return rest, console


@dataclass
class _Prefixed:
    console: ConsoleConfig = field(default_factory=ConsoleConfig)


def parse_console_args(args: Sequence[str], *, prog: str) -> ConsoleConfig:
    """The :class:`ConsoleConfig` that ``args`` (:func:`split_console_args`'s, prefix dropped) set;
    ``--help`` (``--console.help`` on the command line) lists them as spelt there, ``--console.NAME``."""
    from fdtorchrl.cli import parse

    prefixed = [f"--console.{a[2:]}" if a.startswith("--") and a != "--help" else a for a in args]
    return parse(_Prefixed, prefixed, prog=prog, description=ConsoleConfig.__doc__.split("\n\n")[0]).console


def is_console_session(run_dir) -> bool:
    """Whether ``run_dir``'s ``config.json`` names ``operator="console"`` (``False`` for an unreadable one:
    :meth:`~fdtorchrl.session.Session.open` then reports what is wrong with it, as for any session)."""
    from pathlib import Path

    from fdtorchrl.io import CONFIG, read_json

    try:
        config = read_json(Path(run_dir) / CONFIG)  # capped in size and depth: config.json is not trusted
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and config.get("operator") == "console"
