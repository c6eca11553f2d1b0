"""Training commands: FedSAC and its variants in one process (``fedsac``), with owners as processes
(``federated``), and the training experiments (``experiments``: seeds, poisoning)."""
