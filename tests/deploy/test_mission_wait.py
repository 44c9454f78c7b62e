"""A mission waits for the services it drives to serve, not only for their health tokens.

A service's `health/<service>` token is up as soon as its node joins the network, before the service is
built: on a fresh machine the controller compiles its rollout kernel first, and a goal sent then went
unanswered (`make demo`: "no reply from wayfast/wf1/goal within 5.0 s"). Real Zenoh sessions on loopback.
"""
from common import keys as K
from common.config import ServiceSettings
from common.messages import GoalReply, GoalRequest
from common.node import Node
from common.session import open_session
from common.testing import connect_zenoh, free_port, listen_zenoh
from deploy.mission import wait_for_services


def test_a_controller_whose_token_is_up_is_waited_for_until_it_answers_goals():
    port = free_port()
    controller = Node("controller", ServiceSettings(zenoh=listen_zenoh(port)))
    session = open_session(ServiceSettings(zenoh=connect_zenoh(port)).zenoh)
    keys = K.Keys(controller.settings.robot)
    try:
        assert wait_for_services(session, keys, ["controller"], timeout=3.0) == ["controller"]
        asked = []
        controller.queryable(K.GOAL, GoalRequest, lambda req: asked.append(req.action) or GoalReply(accepted=True))
        assert wait_for_services(session, keys, ["controller"], timeout=10.0) == []
        assert asked and set(asked) == {"get"}  # waiting never sets or cancels a goal
    finally:
        session.close()
        controller.close()
