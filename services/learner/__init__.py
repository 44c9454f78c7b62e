"""Self-supervised learning of TravNet from driving experience (offline tools, no Zenoh in the algorithms).

collect (drive the sim, record) -> dataset (labels from the estimator's future mu, nu) -> train ->
evaluate -> learn (the whole loop, and the push to the running perception service).
"""
