"""`python -m pipeline.world --preset mini --out DIR` (same options as `shift-label world`)."""

from pipeline import sigint

# A Ctrl-C while typer and the generator import: one line and exit 130 (`world` releases the hold
# first thing), never a traceback or a half-made world.
sigint.hold()
import typer  # noqa: E402

from pipeline.cli.world_cmd import world  # noqa: E402

if __name__ == "__main__":
    typer.run(world)
