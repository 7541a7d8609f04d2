"""One exception root; subclasses are also the fitting built-ins."""

import pytest

import stereo
from stereo import errors


@pytest.mark.parametrize(
    ("cls", "builtin"),
    [
        (errors.ConfigError, ValueError),
        (errors.InputError, ValueError),
        (errors.InputFileError, OSError),
        (errors.DegenerateError, ValueError),
        (errors.NotEnoughMatchesError, RuntimeError),
    ],
)
def test_family(cls, builtin):
    assert issubclass(cls, stereo.StereoError)
    assert issubclass(cls, builtin)
    with pytest.raises(stereo.StereoError):
        raise cls("x")


def test_root_is_exported():
    assert stereo.StereoError is errors.StereoError
    assert not issubclass(stereo.StereoError, ValueError)
