"""Click options shared by several ``mfm`` commands (same name, same meaning)."""
import click

from pipeline.io import UNITS_TO_MM

#: ``--units mm|cm|m``: units of the scan file's coordinates.
units_option = click.option(
    "--units", type=click.Choice(list(UNITS_TO_MM)), default="mm", show_default=True,
    help="Units of the scan file's coordinates.")

#: ``--model STORE``: the store of a build that holds the model.
model_option = click.option(
    "--model", "store", required=True, help="Store of a build (`mfm build`) holding the model.")
