"""``mappings/etcs.*`` (the built-in contract beside the other shipped layouts) are ``dbc/etcs.*``, byte for byte."""

from __future__ import annotations

import pytest

from tests.conftest import ROOT

#: The packaged files are the source (dbc_path() and builtin_mapping_path() load them); mappings/ holds copies.
COPIES = ("etcs.dbc", "etcs.yaml")


@pytest.mark.parametrize("name", COPIES)
def test_the_shipped_copy_of_the_builtin_contract_is_the_packaged_file(name: str) -> None:
    source, copy = ROOT / "dbc" / name, ROOT / "mappings" / name
    assert copy.read_bytes() == source.read_bytes(), (
        f"mappings/{name} differs from dbc/{name}, its source: edit dbc/{name}, then regenerate the copy "
        f"with `cp dbc/{name} mappings/{name}`"
    )
