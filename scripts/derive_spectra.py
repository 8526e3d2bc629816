"""Derive the package's chromophore tables (``decaysim/data/*.csv``) from the shared reference data.

Reads ``../shared/data/spectra`` (relative to the repository root; override with ``--source``),
resamples every spectrum onto a 1 nm grid inside the visible range covered by its source and
writes cited CSV tables. The source files themselves are never copied.

Usage: ``python scripts/derive_spectra.py [--source DIR] [--out DIR]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
VISIBLE_NM = (380.0, 780.0)

PRAHL = (
    "Molar extinction coefficient of oxy- and deoxyhaemoglobin [cm^-1/M] (decadic, per "
    "tetramer, 64500 g/mol). Source: S. Prahl (OMLC) compilation of W. B. Gratzer "
    "(Med. Res. Council Labs) and N. Kollias (Wellman Labs) data, "
    "https://omlc.org/spectra/hemoglobin/."
)
SEGELSTEIN = (
    "Absorption coefficient of pure water [1/cm]. Source: D. J. Segelstein, "
    "'The complex refractive index of water', M.S. thesis, University of "
    "Missouri-Kansas City (1981)."
)
ZIJLSTRA = (
    "{what} absorptivity [cm^-1/M] (decadic, per tetramer = 4x per haem; source unit "
    "mM^-1 cm^-1 x 1000). Source: W. G. Zijlstra, A. Buursma, W. P. Meeuwsen-van der "
    "Roest, Clin. Chem. 37:1633-1638 (1991); Zijlstra, Buursma, van Assendelft, 'Visible "
    "and near infrared absorption spectra of human and animal haemoglobin' (VSP, 2000)."
)
PHOTOCHEMCAD = (
    "{what} molar extinction coefficient [cm^-1/M] (decadic), {solvent}, scaled to "
    "{peak}. Source: PhotochemCAD 2.1a, H. Du, R. A. Fuh, J. Li, A. Corkan, "
    "J. S. Lindsey, Photochem. Photobiol. 68:141-142 (1998); J. M. Dixon, "
    "M. Taniguchi, J. S. Lindsey, Photochem. Photobiol. 81:212-213 (2005); data via "
    "S. Prahl (OMLC). Resampled: 1 nm boxcar mean, negative noise clipped to 0."
)


def read_columns(path: Path, skip_header: int = 0, delimiter: str | None = None) -> np.ndarray:
    """Numeric columns of a text table, ``#`` comments and ``skip_header`` lines skipped."""
    return np.loadtxt(path, comments="#", skiprows=skip_header, delimiter=delimiter, ndmin=2)


def grid_within(wl: np.ndarray, step: float = 1.0) -> np.ndarray:
    """1 nm grid [nm] covering the overlap of the visible range with ``wl`` [nm]."""
    lo = np.ceil(max(VISIBLE_NM[0], wl.min()))
    hi = np.floor(min(VISIBLE_NM[1], wl.max()))
    return np.arange(lo, hi + step / 2, step)


def boxcar(wl: np.ndarray, values: np.ndarray, grid: np.ndarray, width: float = 1.0) -> np.ndarray:
    """Mean of ``values`` over ``[g - width/2, g + width/2]`` for each grid point (dense data)."""
    cum = np.concatenate([[0.0], np.cumsum(values)])
    lo = np.searchsorted(wl, grid - width / 2, side="left")
    hi = np.searchsorted(wl, grid + width / 2, side="right")
    return (cum[hi] - cum[lo]) / np.maximum(hi - lo, 1)


def write_table(path: Path, header: str, names: tuple[str, ...], columns: list[np.ndarray]) -> None:
    """Write a CSV with ``# `` comment lines, a column-name row and 6 significant digits."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines.append(",".join(names))
    for row in np.column_stack(columns):
        lines.append(",".join(f"{row[0]:g}" if i == 0 else f"{v:.6g}" for i, v in enumerate(row)))
    path.write_text("\n".join(lines) + "\n")
    print(
        f"wrote {path.relative_to(REPO) if path.is_relative_to(REPO) else path} "
        f"({len(columns[0])} rows, {columns[0][0]:g}-{columns[0][-1]:g} nm)"
    )


def zijlstra(src: Path, stem: str) -> tuple[np.ndarray, np.ndarray]:
    """Join Zijlstra's 450-630 and 600-800 nm files (the latter wins the overlap) [nm, cm^-1/M]."""
    low = read_columns(src / f"zijlstra_z_adult_{stem}_450_630.txt")
    high = read_columns(src / f"zijlstra_z_adult_{stem}_600_800.txt")
    low = low[low[:, 0] < high[0, 0]]
    data = np.vstack([low, high])
    grid = grid_within(data[:, 0])
    return grid, 1000.0 * np.interp(grid, data[:, 0], data[:, 1])


def derive(src: Path, out: Path) -> None:
    """Write all derived tables from ``src`` (shared spectra folder) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    hb = read_columns(src / "prahl_hemoglobin_molar_extinction.tsv", skip_header=2)
    grid = grid_within(hb[:, 0])
    write_table(
        out / "haemoglobin_prahl.csv",
        PRAHL,
        ("wavelength_nm", "hbo2", "hb"),
        [grid, np.interp(grid, hb[:, 0], hb[:, 1]), np.interp(grid, hb[:, 0], hb[:, 2])],
    )

    water = read_columns(src / "segelstein1981_water_absorption.csv", skip_header=2)
    grid = grid_within(water[:, 0])
    # Segelstein's table is tabulated on a log-spaced grid: interpolate log(mu_a).
    write_table(
        out / "water_segelstein.csv",
        SEGELSTEIN,
        ("wavelength_nm", "mu_a_per_cm"),
        [grid, np.exp(np.interp(grid, water[:, 0], np.log(water[:, 1])))],
    )

    for stem, name, what in (
        ("hi", "methaemoglobin_zijlstra.csv", "Methaemoglobin (Hi)"),
        ("shb", "sulfhaemoglobin_zijlstra.csv", "Sulfhaemoglobin (SHb)"),
    ):
        grid, eps = zijlstra(src, stem)
        write_table(
            out / name, ZIJLSTRA.format(what=what), ("wavelength_nm", "epsilon"), [grid, eps]
        )

    for file, name, what, solvent, peak in (
        (
            "photochemcad_bilirubin_119.txt",
            "bilirubin_photochemcad.csv",
            "Bilirubin",
            "in chloroform",
            "55,000 cm^-1/M at 450.8 nm (Agati & Fusi 1990)",
        ),
        (
            "photochemcad_beta_carotene_041.txt",
            "beta_carotene_photochemcad.csv",
            "beta-Carotene",
            "in hexane",
            "139,500 cm^-1/M at 451 nm (Zechmeister & Polgar 1943)",
        ),
    ):
        data = read_columns(src / file)
        grid = grid_within(data[:, 0])
        eps = np.clip(boxcar(data[:, 0], data[:, 1], grid), 0.0, None)
        write_table(
            out / name,
            PHOTOCHEMCAD.format(what=what, solvent=solvent, peak=peak),
            ("wavelength_nm", "epsilon"),
            [grid, eps],
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=REPO.parent / "shared" / "data" / "spectra")
    parser.add_argument("--out", type=Path, default=REPO / "decaysim" / "data")
    args = parser.parse_args()
    derive(args.source, args.out)


if __name__ == "__main__":
    main()
