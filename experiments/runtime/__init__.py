"""Host runtime for programs.

  allocator  entry points re-execute with tcmalloc where the machine has it
  files      atomic writes of reports, figures, metrics and benchmark JSON
"""
