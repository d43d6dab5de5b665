"""The files pwfc writes, shared by the simulator (``e2e``) and the analysis (``pipelines``) and
depending on neither: output folders that list every file they hold and refuse what pwfc did not
write (:mod:`pwfc_files.folders`), atomic writers of JSON, CSV and FITS (:mod:`pwfc_files.atomic`),
and the one type of bad input both packages raise (:mod:`pwfc_files.errors`)."""
