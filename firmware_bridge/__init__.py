"""firmware_bridge: fly a MAVLink vehicle with rtalloc's allocator, and a SITL-style MAVLink peer.

* :mod:`firmware_bridge.daemon`: the bridge daemon (``firmware-bridge run``), which streams
  SET_ATTITUDE_TARGET at a fixed rate from rtalloc's position loop and SQP allocation;
* :mod:`firmware_bridge.sitl`: a simulated autopilot (``firmware-bridge sitl``) around rtalloc's
  internal plant, flyable by the daemon, MAVSDK or MAVProxy;
* :mod:`firmware_bridge.link`: a MAVLink link that parses every UDP datagram on its own, counts
  what it drops, signs, and writes a ``.tlog``;
* :mod:`firmware_bridge.frames`: the one place where NED/FRD meets the paper's z-up frame.
"""

import os

# MAVLink 2 throughout (needed for signing); must be set before pymavlink is imported.
os.environ.setdefault("MAVLINK20", "1")

__all__ = ["frames", "link"]
