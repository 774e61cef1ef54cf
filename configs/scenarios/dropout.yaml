# String-encoder stream dropout: the robot holds still, and from t = 1 s on no string-encoder
# packet leaves the robot (its sequence numbers keep counting, as a sensor that samples while
# the link is down). The supervisor must see the string driver go stale and stop.
scenario:
  name: dropout
  description: string-encoder stream stops at t = 1 s; motors and skin keep streaming
  duration_s: 3.0
  seed: 3
  streams:
    strings:
      dropouts:
        - {start_s: 1.0}             # no end: until the run ends
