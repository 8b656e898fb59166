"""The ``mfm`` command line. Each subcommand lives in ``pipeline/cmd_<name>.py``
(a click command called ``command``) and is imported only when it runs, so
``mfm --help`` stays fast. Every ``MfmError`` becomes one line on stderr and
exit status 2."""
import importlib
import sys

import click

from stages.errors import MfmError

# name -> one-line description (shown by `mfm --help`)
COMMANDS = {
    "init": "Write a catalog.yaml with the settings users change, for a folder of scans.",
    "synth": "Write a synthetic scan database with exact ground truth.",
    "register": "Register one scan to the reference topology (cleanup, landmarks, warp, resample).",
    "build": "Build the database: register every scan, then the model and the report (Dask + Zarr).",
    "status": "One row per scan of a build: status, last stage, reason, seconds per stage.",
    "export": "Export registered faces or the model from a build's store.",
    "regions": "Show the five model regions on the reference face.",
    "evaluate": "Compactness, generalisation and specificity of the model (regional vs global PCA).",
    "fit": "Register a new scan and fit the model: 5x5 parameters and reconstruction.",
    "repair": "Repair a defective scan from its valid part with the model prior.",
    "animate": "Apply ICT expression blendshapes to a registered or model face.",
    "sample": "Draw random plausible faces from the model.",
    "calibrate": "Move the reference's landmarks to where your annotators put them (REF.npz).",
    "reference": "Prepare your own template (mesh + 68 landmarks) as a reference (REF.npz).",
    "report": "Write the data-quality report (HTML, CSV, Parquet) of a build.",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        try:
            mod = importlib.import_module(f"pipeline.cmd_{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"pipeline.cmd_{name}":
                raise
            return None
        return mod.command

    def format_commands(self, ctx, formatter):
        rows = [(n, COMMANDS[n]) for n in COMMANDS]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="mfm")
def cli():
    """mfm: Morphable Face Models from databases of 3D face scans.

    Run `mfm build` to build the default synthetic database end to end;
    `mfm COMMAND --help` describes each command."""


def main(argv=None):
    """Console entry point: MfmError -> one line on stderr, exit 2."""
    try:
        rv = cli.main(args=argv, prog_name="mfm", standalone_mode=False)
        if isinstance(rv, int) and rv:
            sys.exit(rv)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("mfm: aborted", err=True)
        sys.exit(130)
    except MfmError as exc:
        click.echo(f"mfm: error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        click.echo("mfm: interrupted", err=True)
        sys.exit(130)
    sys.exit(0)


if __name__ == "__main__":
    main()
