# Reference row: AVs with the AV vehicle type left to SUMO (no control), to separate the vehicle's effect from the controller's.
base: base
method: sumo
controller: sumo
experts: []
