"""Host runtime for programs.

  allocator  entry points re-execute with tcmalloc where the machine has it
  files      atomic writes of reports, figures, metrics and benchmark JSON
  console    library INFO records to a log file, not the console (absl -v to see them)
"""
