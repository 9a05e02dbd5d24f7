"""`fasa serve`: a policy behind an openpi-compatible websocket, with continuous batching.

* :mod:`fasa.serve.protocol`: the msgpack + numpy wire format and request validation;
* :mod:`fasa.serve.batching`: denoising samples at different step counts in one batch;
* :mod:`fasa.serve.server`: the websocket server, one FASA controller per connection;
* :mod:`fasa.serve.client`: a light client shaped like openpi's ``WebsocketClientPolicy``;
* :mod:`fasa.serve.loadtest`: simulated robots replaying recorded episodes against a server.

Importing this package loads nothing heavy; the modules need ``websockets`` and ``msgpack``
(the ``serve`` extra), and the server torch.
"""
