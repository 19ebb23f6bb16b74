"""``clad-data text``: embed every action description of a dataset."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.commands.common import store_option, wait_option

ENCODERS = ("minilm", "s3d", "import")
existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)


@click.command()
@click.option("--dataset", required=True, help="Dataset name in the store.")
@click.option(
    "--encoder",
    type=click.Choice(ENCODERS),
    default="minilm",
    show_default=True,
    help="minilm (384-d, the text extra), s3d (MIL-NCE text tower, 512-d) or import.",
)
@click.option("--name", help="Store the array as text/NAME (default: the encoder's name).")
@click.option("--weights", type=existing_file, help="s3d: s3d_howto100m.pth.")
@click.option("--dictionary", type=existing_file, help="s3d: s3d_dict.npy (the word list).")
@click.option(
    "--embeddings", type=existing_file, help="import: .npz with ids (action index + 1) and emb."
)
@click.option("--batch-size", default=64, show_default=True, help="Descriptions per call.")
@click.option("--device", default="cpu", show_default=True, help="Torch device.")
@store_option
@wait_option
def text(
    dataset: str,
    encoder: str,
    name: str | None,
    weights: Path | None,
    dictionary: Path | None,
    embeddings: Path | None,
    batch_size: int,
    device: str,
    store_url: str,
    wait: float,
) -> None:
    """Embed the action descriptions of DATASET: one row per action in text/<name>.

    \b
    Examples:
      clad-data text --dataset crosstask
      clad-data text --dataset crosstask --encoder s3d \\
          --weights s3d_howto100m.pth --dictionary s3d_dict.npy
      clad-data text --dataset crosstask --encoder import --name s3d \\
          --embeddings act_lang_emb.npz
    """
    from pipeline.encoders.text import TextConfig
    from pipeline.stages.text import embed_actions
    from pipeline.store import Store

    config = TextConfig(
        dataset=dataset,
        encoder=encoder,
        name=name,
        weights=weights,
        dictionary=dictionary,
        embeddings=embeddings,
        batch_size=batch_size,
        device=device,
    )
    result = embed_actions(Store(store_url, wait=wait), config)
    state = "up to date" if result.skipped else "written"
    click.echo(
        f"text/{result.name}: {result.n_actions} actions x {result.dim} ({result.source}; {state})"
    )
