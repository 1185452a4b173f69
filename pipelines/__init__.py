"""histrackmap pipelines: stages, the content-addressed artifact store, the Dask DAG and the CLI."""
