"""Flow-matching policy (pi0-style velocity prediction) with EVE / RTC guidance."""
