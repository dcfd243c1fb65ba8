import importlib

import pytest


@pytest.mark.parametrize("package", ["tvfdit.data", "tvfdit.sim", "tvfdit.train"])
def test_every_lazy_export_resolves(package):
    module = importlib.import_module(package)
    for name in module.__all__:
        assert getattr(module, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        module.nope  # noqa: B018
