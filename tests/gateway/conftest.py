import pytest

from common.testing import connect_zenoh, free_port, listen_zenoh


@pytest.fixture
def zenoh_port():
    return free_port()


@pytest.fixture
def listen(zenoh_port):
    return listen_zenoh(zenoh_port)


@pytest.fixture
def connect(zenoh_port):
    return connect_zenoh(zenoh_port)
