"""Code-generation backends: one sub-package per target language, listed in :mod:`.registry`.

A backend (:class:`~ismpc_gen.backends.base.Backend`) names its templates (in the top-level
``templates/<lang>/`` folder) and the files they become, prints literals, builds the template
context, lists the identifiers the generated code reserves, and may bring verification targets
(:class:`~ismpc_gen.backends.base.Target`, made of :class:`~ismpc_gen.backends.base.Check`
objects). Everything else (``render.render``, ``output.MANAGED_DIRS``, the report's code files,
the spec's reserved names, ``verify.TARGETS``, ``render.PRECISIONS``, the CLI choices) is
derived from the registry.
"""
