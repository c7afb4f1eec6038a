"""What the benchmark scripts share (they run as scripts: ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import json

from rich.console import Console
from rich.table import Table


def print_table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    table = Table(title=title)
    for i, c in enumerate(columns):
        table.add_column(c, justify="left" if i == 0 else "right")
    for r in rows:
        table.add_row(*r)
    Console(width=max(150, Console().width)).print(table)


def emit_summary(summary: dict, path: str | None) -> None:
    """The one-line JSON summary every benchmark ends with (also written to ``path``)."""
    line = json.dumps(summary)
    if path:
        with open(path, "w") as f:
            f.write(line + "\n")
    print(line)


def synthetic_ensemble(member, members: int, key, target_std: float = 1.0):
    """Freshly initialised params of ``members`` MLP members (``powerkit.worldmodels.mlp.MLPMember``),
    stacked, with fixed normalisers: observations mean 0 / std 1, targets ``[Δobs, reward]``
    mean 0 / std ``target_std``. Speed does not depend on what a model learned; a
    small ``target_std`` keeps predicted changes small, so episodes run long as a trained
    model's do. Every member carries the same normalisers, as a trained ensemble's do."""
    import jax
    import jax.numpy as jnp

    from powerkit.worldmodels.member import example_batch, init_ensemble
    from powerkit.worldmodels.mlp import Normalizer

    params = init_ensemble(member, jax.random.split(key, members), example_batch(member.obs_shape, member.action))

    def fixed(dim: int, std: float) -> Normalizer:
        return Normalizer(jnp.zeros((members, dim)), jnp.full((members, dim), std))

    return params._replace(inputs=fixed(member.obs_dim, 1.0), targets=fixed(member.out_dim, target_std))
