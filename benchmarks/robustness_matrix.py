"""The plant-mismatch matrix (issue 19 point 5) from a finished ``robustness`` campaign:
prints the matrix as markdown (the paper's IMC, then the estimator with its targets) and
writes it with its figure.

    flatvpc campaign robustness --out runs/robustness --workers 2
    python benchmarks/robustness_matrix.py --campaign-dir runs/robustness \\
        --figure docs/figures/robustness.png

``flatvpc campaign`` writes the same ``matrix.md`` and ``figures/robustness.png`` into its
folder; this script writes them again from ``results.parquet`` and ``campaign.json`` alone
(elsewhere, or after the targets changed), and prints the matrix.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flatvpc.report.campaign.results import CAMPAIGN_FILE, read_results
from flatvpc.report.campaign.summary import MATRIX_FILE, ROBUSTNESS_FIGURE, write_matrix


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campaign-dir", type=Path, required=True,
                        help="a campaign's folder (results.parquet, campaign.json)")
    parser.add_argument("--markdown", type=Path, default=None,
                        help=f"where the matrix goes (default: DIR/{MATRIX_FILE})")
    parser.add_argument("--figure", type=Path, default=None,
                        help=f"where its figure goes (default: DIR/figures/{ROBUSTNESS_FIGURE})")
    args = parser.parse_args(argv)
    folder: Path = args.campaign_dir
    try:
        described = json.loads((folder / CAMPAIGN_FILE).read_text())
        rows = read_results(folder).to_pylist()
    except (OSError, ValueError) as exc:
        print(f"robustness_matrix: {folder}: {exc}", file=sys.stderr)
        return 2
    cases = described.get("campaign", {}).get("case") or []
    markdown = args.markdown or folder / MATRIX_FILE
    figure = args.figure or folder / "figures" / ROBUSTNESS_FIGURE
    written, drawn = write_matrix(rows, cases, markdown, figure, described.get("name", "campaign"))
    print(written.read_text())
    print(f"wrote {written}" + (f" and {drawn}" if drawn else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
