"""`vxp store check STORE`: verify a stopped store end to end, without changing it.

SQLite's own check (PRAGMA integrity_check, foreign_key_check), the schema version, every place's descriptor against
its checksum and for finite values (service/store.py check_rows), and every index file against its sidecar and the
record's ids (service/index.py check_index_file). Exit status 0: no damage; 1: damage found, each item named (map,
place ids, files); 2: not a store, a store in use by a service, or of another schema version.

The store's lock is held throughout, so no service starts on the store while it is checked.
"""

from __future__ import annotations

import argparse
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np

from common.fsio import FolderInUse, FolderLock
from model.errors import VxpError
from service.index import INDEX_FOLDER, IndexFileError, check_index_file, index_ids, index_path, sidecar_path
from service.store import SCHEMA_VERSION, damaged_places, schema_version

SHOWN = 10  # SQLite problems shown at most


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    check = actions.add_parser("check", help="verify a stopped store: SQLite, schema, descriptor checksums, index"
                               " files; exit 1 if anything is damaged", description=__doc__.splitlines()[0])
    check.add_argument("store", type=Path, metavar="STORE", help="the store folder (vxp serve --store)")


def run(args: argparse.Namespace) -> int:
    return check(args.store)


def check(folder: Path) -> int:
    """Print what the store holds and what is damaged, one line each; 0 when nothing is, 1 otherwise."""
    database = folder / "vxp.sqlite3"
    if not database.is_file():
        raise VxpError(f"{folder} is not a store (it has no vxp.sqlite3)")
    try:
        lock = FolderLock(folder)
    except FolderInUse as err:
        raise VxpError(f"the store {folder} is in use by a VXP service (pid {err.holder}); stop it first") from None
    with lock, closing(sqlite3.connect(database, isolation_level=None)) as conn:
        try:
            problems = _check_sqlite(conn, database)
            if not problems:
                problems = [line for record in _maps(conn) for line in _check_map(conn, folder, *record)]
        except sqlite3.DatabaseError as err:
            problems = [f"{database}: SQLite cannot read it ({err})"]
    for line in problems:
        print(f"DAMAGED: {line}")
    found = f"{len(problems)} problem{'s' if len(problems) > 1 else ''} found" if problems else "no damage found"
    print(f"vxp store check: {folder}: {found}")
    return 1 if problems else 0


def _check_sqlite(conn: sqlite3.Connection, database: Path) -> list[str]:
    """SQLite's integrity and foreign keys, and the schema version (another version is refused: exit 2)."""
    integrity = [row[0] for row in conn.execute("PRAGMA integrity_check")]
    if integrity != ["ok"]:
        return [f"{database}: {line}" for line in integrity[:SHOWN]]
    version = schema_version(conn)
    if version != SCHEMA_VERSION:
        start = "`vxp serve` migrates it at its next start" if version < SCHEMA_VERSION else "upgrade VXP"
        raise VxpError(f"the store {database.parent} has schema version {version}; this VXP checks version"
                       f" {SCHEMA_VERSION}: {start}")
    orphans = conn.execute("PRAGMA foreign_key_check").fetchall()
    print(f"{database}: SQLite integrity ok, schema version {version}, {len(orphans)} rows without their parent")
    return [f"{database}: row {table_row} of table {table} refers to a missing row of {parent}"
            for table, table_row, parent, _ in orphans[:SHOWN]]


def _maps(conn: sqlite3.Connection) -> list[tuple[int, str, str, int]]:
    return conn.execute("SELECT id, name, index_kind, descriptor_dim FROM maps ORDER BY name").fetchall()


def _check_map(conn: sqlite3.Connection, folder: Path, map_id: int, name: str, kind: str, dim: int) -> list[str]:
    """One line on the map, and its problems: damaged places, an index file that fails its sidecar."""
    ids = np.fromiter((row[0] for row in conn.execute("SELECT id FROM places WHERE map_id = ? ORDER BY id",
                                                      (map_id,))), dtype=np.int64)
    damaged = damaged_places(conn, map_id, dim)
    problems = [f"map {name}: place {place_id}: {why} (the next start restores it if the index file holds a copy that"
                " matches its checksum; else upload its file again, or delete it)" for place_id, why in damaged.items()]
    path = index_path(folder / INDEX_FOLDER, map_id)
    if not path.is_file():
        state = "no index file (built at the next start)"
    elif not sidecar_path(path).is_file():
        state = f"{path.name} unverified: no sidecar (written before checksums; rebuilt at the next start)"
    else:
        try:
            saved = np.sort(index_ids(check_index_file(path, kind, dim)))
        except IndexFileError as err:
            problems.append(f"map {name}: index file {path}: {err} (rebuilt from the record at the next start)")
            state = f"{path.name} damaged"
        else:
            intact = np.setdiff1d(ids, list(damaged))
            state = (f"{path.name} ok" if np.array_equal(saved, intact) else
                     f"{path.name} intact but holds {saved.size} places, the record {intact.size} intact ones"
                     " (rebuilt at the next start)")
    print(f"map {name} (id {map_id}, {kind}): {ids.size} places, {len(damaged)} damaged; {state}")
    return problems
