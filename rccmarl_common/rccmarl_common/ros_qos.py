"""The wire contract's QoS as rclpy profiles, made once for the nodes' ROS shells.

:mod:`rccmarl_common.contract` says the QoS as plain :class:`~rccmarl_common.contract.QosSpec`
data (no rclpy, so the pure cores and the bag tools read it too); the sim, the agents, the
attacker and the driver import their profiles from here, so all of them publish and subscribe
with the same ones. Importing this module imports rclpy.
"""

from __future__ import annotations

from rccmarl_common import contract as wire

#: The system's profile (:data:`rccmarl_common.contract.QOS`): the nodes' publishers.
QOS = wire.rclpy_qos()
#: Every subscription of the sim, agents, attacker and driver: keep-all
#: (:data:`rccmarl_common.contract.READER_QOS`).
READER_QOS = wire.rclpy_qos(wire.READER_QOS)
#: The attacker's relayed camera frames (:data:`rccmarl_common.contract.RELAY_QOS`).
RELAY_QOS = wire.rclpy_qos(wire.RELAY_QOS)
