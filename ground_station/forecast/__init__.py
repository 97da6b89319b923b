"""The station's hotspot forecaster, training side (issue 9 item 2): the conv + temporal
transformer network (`model`), training on simulator rollouts, held-out metrics against
persistence and the threshold ablation (`metrics`), ONNX export + verification and versioned
releases (`train`). The station runs the exported graph without torch: `phase1.forecast`."""
