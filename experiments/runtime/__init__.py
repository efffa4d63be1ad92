"""Host runtime for programs.

  allocator  entry points re-execute with tcmalloc where the machine has it
  xla_options  the XLA:CPU options entry points turn on by default (HTT_XLA_OPTIONS=none: XLA's own)
  files      atomic writes of reports, figures, metrics and benchmark JSON
  console    library INFO records to a log file, not the console (absl -v to see them)
"""
