"""`python -m pipeline.world --preset mini --out DIR` (same options as `shift-label world`)."""

import typer

from pipeline.cli.world_cmd import world

if __name__ == "__main__":
    typer.run(world)
