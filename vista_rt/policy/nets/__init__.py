"""Network building blocks of the learned policies: DP3's point and state encoders, the
conditional 1-D UNet, the deformation (VDF) encoders with the energy gate, the tactile CNN and
the DDIM sampler."""
