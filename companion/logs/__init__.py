"""Flight logs: recording our own sessions (:mod:`.recording`), replaying them through the same
core (:mod:`.replay`), reading autopilot logs (:mod:`.readers`: ArduPilot DataFlash, PX4 ULog,
MAVLink tlog, the real-flight CSV importer) and analysing either (:mod:`.analyze` dispatches:
autopilot logs there, sessions in :mod:`.session_analysis`; :mod:`.report` is what both share)."""
