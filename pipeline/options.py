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

#: ``--reference REF.npz``: a reference written by ``mfm calibrate`` or ``mfm reference``
#: (or ``builtin``).
reference_option = click.option(
    "--reference", "reference", default="builtin", show_default=True,
    help="The reference template: `builtin` (the shipped ICT face), a REF.npz written "
         "by `mfm calibrate` (the same mesh, landmarks where your annotators put them) or "
         "by `mfm reference` (your own template mesh and landmarks).")
