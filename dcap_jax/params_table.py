"""Print the parameter table of a dCAP preset next to the paper's (appendix, "Runtime and Memory").

    python -m dcap_jax.params_table --preset full

Counts come from ``jax.eval_shape`` (nothing is allocated; a few seconds on a CPU). For ``full``
it prints, within 1 % of the paper: VGGT backbone ~908 M (frozen), CCA 16.8 M, CTA 16.8 M,
refinement 216.2 M.
"""

from __future__ import annotations

import argparse

from dcap_jax.models.config import PRESETS
from dcap_jax.models.dcap import get_config, param_counts

ROWS = (
    ("encoder", "Backbone (VGGT-shaped stub)"),
    ("cca", "Camera Cross-Attention (CCA)"),
    ("cta", "Camera Temporal Self-Attention (CTA)"),
    ("refine", "AdaLN-guided pose refinement module"),
)
PAPER_M = {"encoder": 909.1, "cca": 16.8, "cta": 16.8, "refine": 216.2}


def format_table(preset: str, **overrides) -> str:
    """Markdown table: module, parameters (M), trainable, and the paper's count for ``full``."""
    cfg = get_config(preset, **overrides)
    counts = param_counts(cfg)
    with_paper = preset == "full" and not overrides
    head = "| Module | #Params | #Params (M) | Trainable |" + (" Paper (M) |" if with_paper else "")
    rule = "|---|---:|---:|:---:|" + ("---:|" if with_paper else "")
    lines = [f"dCAP preset {preset!r} (encoder {cfg.encoder!r}, token width {cfg.token_dim})", "", head, rule]
    mask_trainable = {"encoder": not cfg.frozen_encoder}
    for key, label in ROWS:
        if key not in counts:
            continue
        mark = "yes" if mask_trainable.get(key, True) else "no"
        row = f"| {label} | {counts[key]:,} | {counts[key] / 1e6:.1f} | {mark} |"
        lines.append(row + (f" {PAPER_M[key]:.1f} |" if with_paper else ""))
    total = counts["trainable"]
    lines.append(f"| Trainable total | {total:,} | {total / 1e6:.1f} | |" + (" |" if with_paper else ""))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="full", choices=sorted(PRESETS))
    parser.add_argument("--no-cca", action="store_true", help="the w/o CCA ablation")
    parser.add_argument("--no-cta", action="store_true", help="the w/o CTA ablation")
    args = parser.parse_args(argv)
    overrides = {}
    if args.no_cca:
        overrides["use_cca"] = False
    if args.no_cta:
        overrides["use_cta"] = False
    print(format_table(args.preset, **overrides))


if __name__ == "__main__":
    main()
