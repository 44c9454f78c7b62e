import os

import pytest

from deploy.field_rig import FieldRig

pytestmark = pytest.mark.netns


@pytest.fixture
def rig(tmp_path):
    """Robot, laptop and stranger hosts with generated certificates, credentials and field profiles."""
    if os.geteuid() != 0:
        pytest.fail("the field-network tests need root for network namespaces (CI runs as root)")
    with FieldRig(tmp_path) as rig:
        yield rig
