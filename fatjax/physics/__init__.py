"""Layer 1, the physics: the n-link planar arm (arm), the DC motors (motor), the wall (contact),
the plant that joins them (plant), the desired path (trajectory), the impedance target
(impedance), the Fourier basis (basis), exact trigonometry (trig) and the signals passed between
plant and controller (signals). The equations are stated in docs/model.md."""
