"""Work with a stored adaptation session (a run directory of the main job).

    python recipes/session.py resume RUN_DIR                 # continue a killed session
    python recipes/session.py reinvert RUN_DIR --inverter anderson --inverter_kwargs.tol 1e-5
    python recipes/session.py export RUN_DIR OUT_DIR         # the raw corrections as a dataset

``reinvert`` recomputes every stored intervention target from the raw
corrections with the given FlowDAgger settings (inverter, its options, the
filters) and checkpoints; a later ``resume`` trains on the new targets.
"""
import logging
import sys

from fdtorchrl.config import apply_overrides
from fdtorchrl.data.corrections import export_corrections
from fdtorchrl.experiment import format_summary
from fdtorchrl.logs import quiet_logs
from fdtorchrl.session import Session

USAGE = __doc__.split("\n\n")[1]


def main(argv: list[str]) -> None:
    logging.basicConfig(level=logging.WARNING)
    quiet_logs()
    if len(argv) < 2 or argv[0] not in ("resume", "reinvert", "export"):
        raise SystemExit(f"usage:\n{USAGE}")
    command, run_dir, rest = argv[0], argv[1], argv[2:]
    if command == "resume":
        print(format_summary(Session.open(run_dir).run()))
    elif command == "reinvert":
        session = Session.open(run_dir, algo=apply_overrides({}, rest))
        out = session.reinvert()
        session.close()
        print(f"re-inverted {out['kept'] + out['dropped']} corrections: {out['kept']} kept, {out['dropped']} dropped")
    else:
        if len(rest) != 1:
            raise SystemExit(f"usage:\n{USAGE}")
        print(f"wrote {export_corrections(run_dir, rest[0])}")


if __name__ == "__main__":
    main(sys.argv[1:])
