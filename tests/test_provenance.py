"""Provenance helpers: what every checkpoint, bundle and benchmark JSON records."""

from gms_jax import provenance


def test_git_revision_names_this_tree_or_the_override(monkeypatch):
    monkeypatch.delenv("GMS_JAX_GIT_REVISION", raising=False)
    own = provenance.git_revision()
    assert own and own != "override-1234"
    monkeypatch.setenv("GMS_JAX_GIT_REVISION", " override-1234 ")
    assert provenance.git_revision() == "override-1234"
    monkeypatch.setenv("GMS_JAX_GIT_REVISION", "")
    assert provenance.git_revision() == own  # empty: not an override


def test_cpu_name_is_a_model_name():
    name = provenance.cpu_name()
    assert isinstance(name, str) and name.strip() and "\n" not in name
