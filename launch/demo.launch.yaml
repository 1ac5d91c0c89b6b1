# The demo graph: a clip replayed in real time, and the torque estimator turning each pose
# into joint torques, ground reaction forces and the paper's feature sets on /features.
#
#   torquematch launch launch/demo.launch.yaml clip:=PATH/TO/CLIP.amc
#   torquematch topic echo /features --field contact_force
#
# `torquematch demo` starts this graph on a clip of $TORQUEMATCH_DATA and reports live.
launch:
- arg:
    name: clip
    description: the clip to replay, a .bvh or .amc file (.gz too)
- arg:
    name: speed
    default: "1.0"
    description: times real time (0 plays as fast as possible)
- arg:
    name: loop
    default: "false"
    description: start the clip again at its end
- arg:
    name: mass_kg
    default: "70.0"
    description: total body mass of the estimator's body model, kg
- arg:
    name: body
    default: canonical
    description: canonical (the same body for every actor) or actor (the clip's bone lengths)
- include:
    file: replay.launch.yaml
    arg:
    - {name: clip, value: $(var clip)}
    - {name: speed, value: $(var speed)}
    - {name: loop, value: $(var loop)}
    - {name: respawn, value: "true"}
    - {name: wait_for, value: /estimator}
    - {name: skeleton_period_s, value: "0.25"}
- node:
    exec: torque_estimator
    name: estimator
    respawn: true
    param:
    - {name: mass_kg, value: $(var mass_kg)}
    - {name: body, value: $(var body)}
