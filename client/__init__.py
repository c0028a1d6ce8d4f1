"""A Python client for the service's worlds routes (client.http) and a Gymnasium vector
environment over its batch route (client.vector_env, which needs the `client` extra's gymnasium).

    from client import Client, ImpulseVectorEnv
"""
from client.http import Client, RequestFailed, bodies, json_document


def __getattr__(name):
    if name == "ImpulseVectorEnv":  # gymnasium is imported only when the environment is asked for
        from client.vector_env import ImpulseVectorEnv

        return ImpulseVectorEnv
    raise AttributeError(name)


__all__ = ["Client", "RequestFailed", "bodies", "json_document", "ImpulseVectorEnv"]
