import pytest

from aqf.config import AQFConfig


@pytest.fixture(scope="session")
def sim_cfg():
    return AQFConfig().sim
