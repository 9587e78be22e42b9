"""forcetrace, the tool: the command line, one run (distributed or in-process), the launcher
that starts and supervises the services, sweeps, MCAP export and the replay study.

The services (``services/``) are the processes of a run; this package starts and studies
them and is imported by none of them.
"""
