# GLOSA eco-driving controller on every AV (no training).
base: base
method: glosa
controller: glosa
experts: []
