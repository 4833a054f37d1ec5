"""docs/configuration.md is generated from config.py and must be up to date."""
from pathlib import Path

from plgslam.config import SLAMConfig, to_dict
from plgslam.config_docs import keys, markdown

DOC = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"


def _leaves(d, prefix=""):
    for k, v in d.items():
        yield from (_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [prefix + k])


def test_every_key_has_a_meaning():
    ks = keys()
    assert [k for k, _, _ in ks] == list(_leaves(to_dict(SLAMConfig())))
    assert [k for k, _, note in ks if not note] == []


def test_configuration_md_is_up_to_date():
    assert DOC.read_text() == markdown(), "regenerate: python -m plgslam.config_docs > docs/configuration.md"
