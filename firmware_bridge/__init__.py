"""firmware_bridge: fly a MAVLink vehicle with rtalloc's allocator, and a SITL-style MAVLink peer.

* :mod:`firmware_bridge.daemon`: the bridge daemon (``firmware-bridge run``), which streams
  SET_ATTITUDE_TARGET at a fixed rate from rtalloc's position loop and SQP allocation;
* :mod:`firmware_bridge.sitl`: a simulated autopilot (``firmware-bridge sitl``) around rtalloc's
  internal plant, flyable by the daemon, MAVSDK or MAVProxy;
* :mod:`firmware_bridge.config`: the daemon's settings, each with its type and range;
* :mod:`firmware_bridge.vehicle`: the daemon's trusted view of the vehicle and its commander
  (every command acknowledged and its effect seen);
* :mod:`firmware_bridge.flightlog`: the flight log, readable after a kill, degrading on errors;
* :mod:`firmware_bridge.link`: a MAVLink link that never blocks, parses every UDP datagram on
  its own with bounded work (:mod:`firmware_bridge.framing`), counts what it drops, signs, and
  writes a ``.tlog``;
* :mod:`firmware_bridge.frames`: the one place where NED/FRD meets the paper's z-up frame.
"""

import os

# MAVLink 2 throughout (needed for signing); must be set before pymavlink is imported.
os.environ.setdefault("MAVLINK20", "1")

__all__ = ["frames", "link"]
