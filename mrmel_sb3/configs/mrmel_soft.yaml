# MRMEL with soft gating: softmax weights over the pool, Gaussian centred on the weighted nominal.
base: mrmel
method: mrmel_soft
gating: soft
