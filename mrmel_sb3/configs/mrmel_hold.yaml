# MRMEL with the expert held for 10 steps (5 s): our variant; the paper re-chooses at every 0.5 s step.
base: mrmel
method: mrmel_hold
hold_steps: 10
