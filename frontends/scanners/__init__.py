"""Two-sensor rotating FMCW radar scanners of seed paper 002: sensor model, lateration and ASR front-ends."""
