"""`forewarn openpi-proxy`: FOREWARN in front of an openpi policy server, speaking openpi's websocket
protocol to the robot. keymap: an openpi observation -> a steer observation and task; upstream: N chunks
from the robot's policy servers; steering: where the choice is made (in process, HTTP, zenoh); proxy:
the websocket server and the command."""
