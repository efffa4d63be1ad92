"""The paper's tables from one command (`python -m experiments.reproduce`).

  run     pretraining of MAE and HTT, every probe, the unseen sensor; resumable
  tables  the tables as Markdown
  claims  which of the paper's claims hold on this data
  report  report.md: claims, tables and figures on one page
"""
