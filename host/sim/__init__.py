"""Studies in one process: the deterministic lock-step wiring of firmware and board
(:mod:`.lockstep`), the SPEC §6 segment metrics on the board's true position
(:mod:`.metrics`) and the open-loop board experiments (:mod:`.openloop`)."""
