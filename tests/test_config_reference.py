"""fatjax.config.reference: docs/config.md is generated from the schema and kept up to date."""

from pathlib import Path

from fatjax.config import load as config
from fatjax.config import reference as config_reference

PAGE = Path(__file__).resolve().parents[1] / "docs" / "config.md"


def test_docs_config_md_is_up_to_date():
    expected = config_reference.render()
    actual = PAGE.read_text(encoding="utf-8") if PAGE.exists() else ""
    assert actual == expected, (
        f"docs/config.md is out of date with fatjax.config.load.schema(); regenerate it with `{config_reference.REGENERATE}`"
    )


def test_every_schema_key_is_documented():
    page = config_reference.render()
    for table, fields in config.schema().items():
        assert f"## [{table}]" in page
        for key in fields:
            assert f"| `{table}.{key}` |" in page, f"{table}.{key}"


def test_free_tables_point_to_their_pages():
    page = config_reference.render()
    for table, (doc, _) in config_reference.FREE_TABLE_PAGES.items():
        assert f"`[{table}]`" in page and f"({doc})" in page


def test_main_prints_the_page(capsys):
    assert config_reference.main() == 0
    assert capsys.readouterr().out == config_reference.render()
