"""Running the stack as OS processes: the board and firmware processes (:mod:`.processes`),
the state file that lets CLI commands find a running stack (:mod:`.state`), and the
in-process multi-axis CAN stack (:mod:`.can_stack`)."""
