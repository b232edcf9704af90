"""The list of subcommands, one module each."""

from .euclidean import euclidean
from .evaluate import evaluate
from .import_tracks import import_tracks
from .simulate import simulate

# `selfcal simulate planar` registers itself on the `simulate` group from its
# own module (selfcal_cli/cli/simulate_planar.py: `simulate.add_command(planar)`);
# import that module here, after `simulate`.

COMMANDS = [euclidean, simulate, evaluate, import_tracks]
