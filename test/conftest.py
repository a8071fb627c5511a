"""Shared test setup: loopback-only DDS for every ROS process, one torch thread, small temp datasets, the
model the live-node tests serve and a real-time feeder of the sample flight."""
import os
import sys
import time
from pathlib import Path

import pytest
from ros_helpers import SESSION_DOMAINS, claim_domain

from lhdyn_ros import resources

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / "bags" / "flight_000_lemniscate"
os.environ.update(resources.loopback_env())
# one DDS domain per test process, each pytest-xdist worker's held by it alone on this machine: concurrent
# sessions (each with its own /predictor_node) must not answer each other's clients
os.environ["ROS_DOMAIN_ID"] = str(claim_domain(*SESSION_DOMAINS))
# one torch thread in every test process (each xdist worker) and in the processes they start: set before
# torch is imported, which reads it then
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_collection_modifyitems(items):
    """Every ``ros`` test is an ``integration`` test (the tiers: pytest.ini). Under pytest-xdist (.ci/run:
    ``--dist loadfile --no-loadscope-reorder``, a module's tests in one worker, modules handed out in this
    order) the modules with a ``slow`` test go first, then those with an ``integration`` test, then the unit
    modules, so that no long module starts last while the other workers idle."""
    for item in items:
        if item.get_closest_marker("ros") and not item.get_closest_marker("integration"):
            item.add_marker(pytest.mark.integration)
    if os.environ.get("PYTEST_XDIST_WORKER"):
        tier = {}
        for item in items:
            rank = 0 if item.get_closest_marker("slow") else 1 if item.get_closest_marker("integration") else 2
            tier[item.path] = min(tier.get(item.path, 2), rank)
        items.sort(key=lambda item: tier[item.path])  # stable: each module's tests keep their order


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """After each module, torch back on one thread in this process: a node built here (candidate_node's
    ``candidate_torch_threads``, a planner's ``torch_threads``) sets its own count, which would stay for the
    next modules of this worker (two threads per worker on two cores, beside the other worker)."""
    yield
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def node_model(tmp_path_factory) -> str:
    """The checkpoint the live-node tests serve: the bundled model, else an untrained one of its shape."""
    if resources.bundled_model().is_file():
        return str(resources.bundled_model())
    from lhdyn_ros import checkpoint, model
    path = tmp_path_factory.mktemp("model") / "untrained.pt"
    checkpoint.save_checkpoint(path, model.build_model(model.preset("compact")), 100.0)
    return str(path)


@pytest.fixture(scope="module")
def own_domain():
    """The DDS domain of a module's ROS tests: the session's (a module that needs one of its own, e.g. because it
    kills participants that then linger in discovery for their 20 s lease, overrides this fixture)."""
    yield


@pytest.fixture(scope="module")
def ros_client(own_domain):
    """rclpy started for the module (on its domain) and one :class:`lhdyn_ros.tools.replay.ReplayClient` node."""
    import rclpy

    from lhdyn_ros.tools.replay import ReplayClient
    rclpy.init()
    client = ReplayClient()
    yield client
    client.destroy_node()
    rclpy.shutdown()


class Feeder:
    """Streams the sample flight at 100 Hz in real time, sample by sample, with optional corruption."""

    def __init__(self, client, bag):
        from diagnostic_msgs.msg import DiagnosticArray  # ROS modules only for the tests that use ROS
        from nav_msgs.msg import Path as PathMsg

        from lhdyn_ros.tools.replay import QOS, load_flights
        self.c = client
        self.f = load_flights([bag], seconds=14.0)[0]
        self.i = 0
        self.stamp = client.get_clock().now().nanoseconds
        self.paths, self.diag = [], {}
        client.create_subscription(PathMsg, "/predictor_node/forecast", self.paths.append, QOS)
        client.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)

    def _on_diag(self, msg):
        for s in msg.status:
            if s.name == "lhdyn_ros: predictor_node":
                self.diag = {"level": s.level, "message": s.message, **{kv.key: kv.value for kv in s.values}}

    def count(self, key):
        return int(self.diag.get(f"count.{key}", 0))

    def run(self, seconds, rate=100.0, motors=True, motor_data=None, mutate=None, dstamp_ns=None):
        import rclpy
        from std_msgs.msg import Float32MultiArray

        from lhdyn_ros.tools.replay import motor_msg, odometry_msg
        step = int(round(1e9 / rate))
        t_end = time.monotonic() + seconds
        next_due = time.monotonic()
        while time.monotonic() < t_end:
            i = self.i % len(self.f.t)
            if motors:
                self.c.pub_motor.publish(motor_msg(self.f.u[min(i * 2, len(self.f.u) - 1)])
                                         if motor_data is None else Float32MultiArray(data=motor_data))
            self.stamp += step if dstamp_ns is None else dstamp_ns
            msg = odometry_msg(self.f, min(i * 2, len(self.f.t) - 1), self.stamp)
            if mutate:
                mutate(msg)
            self.c.pub_odom.publish(msg)
            self.i += 1
            next_due += 1.0 / rate
            while True:
                left = next_due - time.monotonic()
                if left <= 0:
                    break
                rclpy.spin_once(self.c, timeout_sec=left)

    def settle(self, seconds=1.2):
        self.c.spin_for(seconds)

    def forecasts_during(self, seconds, **kw):
        n0 = len(self.paths)
        self.run(seconds, **kw)
        self.c.spin_for(0.2)
        return len(self.paths) - n0


@pytest.fixture(scope="session")
def make_feeder():
    """``make_feeder(client)``: a :class:`Feeder` of the sample flight through a ReplayClient."""
    return lambda client: Feeder(client, SAMPLE_BAG)
