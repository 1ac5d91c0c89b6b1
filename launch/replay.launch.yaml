# Replay a recorded clip (or a bag) through the graph, with its original timing.
#
#   torquematch launch launch/replay.launch.yaml clip:=PATH/TO/CLIP.amc
#   torquematch launch launch/replay.launch.yaml clip:=run.mcap source:=bag speed:=2
#
# The streamer publishes /mocap/skeleton and /mocap/pose; watch them with
# `torquematch topic hz /mocap/pose` or record them with `torquematch bag record`.
launch:
- arg:
    name: clip
    description: the clip to replay, a .bvh or .amc file (.gz too) or an .mcap bag (source:=bag)
- arg:
    name: source
    default: file
    description: file for a clip, bag for an MCAP bag recorded by `torquematch bag record`
- arg:
    name: rate
    default: "0"
    description: published pose rate in Hz (0 keeps the clip's own)
- arg:
    name: speed
    default: "1.0"
    description: times real time (0 plays as fast as possible)
- arg:
    name: loop
    default: "false"
    description: start the clip again at its end
- arg:
    name: exit_at_end
    default: "false"
    description: stop the streamer (and so the launch) once the clip has played
- arg:
    name: wait_for
    default: ""
    description: nodes (comma-separated) to see running on /status before playing
- arg:
    name: respawn
    default: "false"
    description: restart the streamer if it dies
- arg:
    name: skeleton_period_s
    default: "1.0"
    description: seconds between re-sends of the skeleton (what a late or restarted consumer waits for)
- node:
    exec: mocap_streamer
    name: streamer
    respawn: $(var respawn)
    param:
    - {name: source, value: $(var source)}
    - {name: clip, value: $(var clip)}
    - {name: bag, value: $(var clip)}
    - {name: rate, value: $(var rate)}
    - {name: speed, value: $(var speed)}
    - {name: loop, value: $(var loop)}
    - {name: exit_at_end, value: $(var exit_at_end)}
    - {name: wait_for, value: $(var wait_for)}
    - {name: skeleton_period_s, value: $(var skeleton_period_s)}
