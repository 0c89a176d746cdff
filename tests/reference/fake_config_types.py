"""Config containers for make_fake_training_checkpoint.py, in an importable module (as omegaconf is for a
real DP3 checkpoint): unpickling the checkpoint needs this folder on PYTHONPATH."""


class AttrNode:
    """Attribute access, like a namespace."""

    def __init__(self, d):
        for k, v in d.items():
            setattr(self, k, wrap(v, AttrNode))


class ItemNode:
    """Item access and keys() only, like OmegaConf's DictConfig."""

    def __init__(self, d):
        self._d = {k: wrap(v, ItemNode) for k, v in d.items()}

    def keys(self):
        return self._d.keys()

    def __getitem__(self, k):
        return self._d[k]


def wrap(v, cls):
    if isinstance(v, dict):
        return cls(v)
    if isinstance(v, list):
        return [wrap(x, cls) for x in v]
    return v
