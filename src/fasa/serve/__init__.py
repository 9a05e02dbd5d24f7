"""`fasa serve`: a policy behind an openpi-compatible websocket, with continuous batching.

* :mod:`fasa.serve.protocol`: the msgpack + numpy wire format and request validation;
* :mod:`fasa.serve.batching`: denoising samples at different step counts in one batch;
* :mod:`fasa.serve.server`: the websocket server (connections, limits, health, shutdown);
* :mod:`fasa.serve.service`: the policy side: one :class:`~fasa.runtime.FASARuntime` per connection, the reply;
* :mod:`fasa.serve.loading`: which policy a server runs, under which mode (``load_service``);
* :mod:`fasa.serve.client`: a light client shaped like openpi's ``WebsocketClientPolicy``;
* :mod:`fasa.serve.loadtest`: simulated robots replaying recorded episodes against a server.

Importing this package loads nothing heavy; the modules need ``websockets`` and ``msgpack``
(the ``serve`` extra), and the server torch.
"""
