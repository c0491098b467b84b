"""Which blocks of the packaged ersac.yml are tuned: those under a ``# tuned:`` comment."""

import itertools

from sb3_ersac.zoo import hyperparams_path


def tuned_ersac_tasks() -> set[str]:
    """The tasks of ersac.yml whose block comes under a "# tuned:" comment."""
    lines = hyperparams_path("ersac").read_text().splitlines()
    return {line.rstrip(":") for previous, line in itertools.pairwise(lines) if previous.startswith("# tuned:")}
