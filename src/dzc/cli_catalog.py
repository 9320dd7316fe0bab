"""``dzc catalog import|list|info|remove``: user catalogs in dzc's cache (thin layer over :mod:`dzc.catalog`)."""

from __future__ import annotations

import argparse
import json
import sys

CATALOG_EPILOG = """examples:
  dzc catalog import band.csv --name band34          a Gaia archive table (CSV, ECSV, FITS, VOTable)
  dzc catalog import ucac4.csv --name ucac4 --epoch 2000.0 \\
      --columns id=UCAC4,ra=RAJ2000,dec=DEJ2000,pmra=pmRA,pmdec=pmDE,mag=f.mag
  dzc catalog import tyc2.dat --name tycho2          Tycho-2 (CDS I/259), positions at J2000
  dzc catalog list
  dzc catalog info band34
then a manifest says "catalog": "band34" (or "catalog": "band.csv", imported on first use)
"""


def add_parser(sub) -> None:
    """Register ``dzc catalog ...`` on the top-level subparsers."""
    c = sub.add_parser("catalog", help="import, list and describe user star catalogs", epilog=CATALOG_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    cs = c.add_subparsers(dest="catalog_command", metavar="ACTION")
    imp = cs.add_parser("import", help="read a star table into dzc's catalog cache")
    imp.add_argument("file", metavar="FILE")
    imp.add_argument("--name", required=True, help="the name manifests use (letters, digits, . _ -)")
    imp.add_argument("--format", choices=("csv", "ecsv", "fits", "votable", "tycho2"),
                     help="default: from the file name")
    imp.add_argument("--columns", metavar="MAP", help="KEY=COLUMN,... with KEY of id, ra, dec, pmra, pmdec, "
                     "parallax, epoch, mag (degrees, mas/yr with cos dec, mas); default: the Gaia archive's names")
    imp.add_argument("--epoch", type=float, metavar="JYEAR", help="epoch of the positions for a file without "
                     "ref_epoch (e.g. 2000.0)")
    imp.add_argument("--mag-limit", type=float, help="drop fainter stars")
    imp.add_argument("--ignore-pm", action="store_true", help="store no proper motions (all stars flagged)")
    imp.add_argument("--json", action="store_true", help="print what was stored as JSON")
    lst = cs.add_parser("list", help="the bundled and imported catalogs")
    lst.add_argument("--json", action="store_true")
    info = cs.add_parser("info", help="what an imported catalog holds")
    info.add_argument("name", metavar="NAME")
    info.add_argument("--json", action="store_true")
    rm = cs.add_parser("remove", help="delete an imported catalog from the cache")
    rm.add_argument("name", metavar="NAME")


def run(args) -> int:
    """Run ``dzc catalog ACTION``; errors are :class:`dzc.errors.CatalogError` (the CLI prints them)."""
    from . import catalog

    action = args.catalog_command
    if action == "import":
        result = catalog.import_catalog(args.file, args.name, fmt=args.format, columns=args.columns,
                                        epoch_jyear=args.epoch, mag_limit=args.mag_limit, ignore_pm=args.ignore_pm)
        print(json.dumps(result.meta, indent=1) if args.json else _summary(result.meta))
        return 0
    if action == "list":
        rows = catalog.list_catalogs()
        if args.json:
            print(json.dumps(rows, indent=1))
        for r in rows if not args.json else ():
            what = "bundled" if r["bundled"] else f"{r['n_stars']:>10d} stars  {r['source']}"
            print(f"{r['name']:<24s} epoch {r['epoch_jyear']:.2f}  {what}")
        return 0
    if action == "info":
        meta = catalog.catalog_info(args.name)
        print(json.dumps(meta, indent=1) if args.json else _summary(meta))
        return 0
    if action == "remove":
        catalog.store.remove_imported(args.name)
        print(f"removed {args.name}")
        return 0
    print("dzc: error: dzc catalog: give an action: import, list, info or remove", file=sys.stderr)
    return 2


def _summary(m: dict) -> str:
    dropped = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in m["dropped"].items() if v) or "none"
    return (f"{m['name']}: {m['n_stars']} stars from {m['source']} ({m['format']})\n"
            f"  epoch {m['epoch_jyear']:.3f}, G/mag {m['mag_min']:.2f} to {m['mag_max']:.2f}, "
            f"dec {m['dec_min_deg']:.3f} to {m['dec_max_deg']:.3f} deg\n"
            f"  without proper motion: {m['n_no_pm']} (flagged, weighted down), without parallax: "
            f"{m['n_no_parallax']}\n  rows read {m['n_rows_read']}, dropped: {dropped}; "
            f"import took {m['import_s']:.2f} s")
